"""A live script's work as a run on the procedure engine: each operation a unit, run in the order the script
asks for them, with the run log, `run-ctl pause | resume | abort` and the dead-man lease of any rainbot run.

The script waits for each operation; the engine runs it on its own thread. A failure (an e-stop, a device
error) ends the run there, its log saying why, and is raised to the script, as every later operation is
until the script sets up again: a live script cannot be resumed from its log.
"""

from __future__ import annotations

import queue
import threading
from collections.abc import Callable, Iterator
from concurrent.futures import Future
from pathlib import Path
from typing import Any

from ..lab.engine import Aborted, Document, Engine, Unit
from ..shared.config import BenchConfig
from ..shared.errors import RainbotError, Refused


class LivePlan:
    """The units are what the script submits, one at a time (the engine asks for the next when it is free)."""

    def __init__(self, name: str) -> None:
        self.name = name
        self.engine: Engine | None = None
        self._todo: queue.Queue[tuple[str, Callable[[], Any], Future] | None] = queue.Queue()
        self.count = 0

    def bind(self, engine: Engine) -> None:
        self.engine = engine

    def header(self) -> Document:
        return {"script": self.name}

    def check_log(self, start: Document) -> None:
        raise RainbotError("a live script's run cannot be resumed from its log: run the script again")

    def resume(self, records: list[Document]) -> None:
        pass

    def recovered(self, records: list[Document]) -> None:
        pass

    def size(self) -> int:
        return max(1, self.count)

    def submit(self, kind: str, fn: Callable[[], Any]) -> Future:
        fut: Future = Future()
        self._todo.put((kind, fn, fut))
        return fut

    def close(self) -> None:
        self._todo.put(None)

    def units(self) -> Iterator[Unit]:
        assert self.engine is not None
        while True:
            try:
                item = self._todo.get(timeout=0.2)
            except queue.Empty:
                if self.engine.abort_requested():
                    raise Aborted from None
                continue
            if item is None:
                return
            kind, fn, fut = item
            self.count += 1

            def run(fn: Callable[[], Any] = fn, fut: Future = fut) -> None:
                try:
                    fut.set_result(fn())
                except BaseException as exc:
                    fut.set_exception(exc)
                    raise

            yield Unit(f"op {self.count}", kind, run)


class LiveRun:
    """The engine on the bus for one script: started by `open`, each operation through `do`, ended by `close`."""

    def __init__(self, config: BenchConfig, lab: Any, name: str, log_path: Path) -> None:
        self.plan = LivePlan(name)
        self.engine = Engine(config, lab, self.plan, log_path, wait_on_failure=False)
        self.ended: BaseException | str | None = None  # why the run is over (an error, or its final state)
        self._thread: threading.Thread | None = None

    def open(self) -> None:
        self.engine.start()
        self._thread = threading.Thread(target=self._execute, name="plr-run", daemon=True)
        self._thread.start()

    def _execute(self) -> None:
        try:
            self.ended = self.engine.execute(resume=False)
        except BaseException as exc:  # the failed unit's error, already raised to the script
            self.ended = exc
        finally:
            self._fail_pending()

    def _fail_pending(self) -> None:
        while True:
            try:
                item = self.plan._todo.get_nowait()
            except queue.Empty:
                return
            if item is not None:
                item[2].set_exception(self._why())

    def _why(self) -> RainbotError:
        if isinstance(self.ended, RainbotError):
            return type(self.ended)(f"the run has ended ({self.ended.message}): reset what is latched, then "
                                    "set up again", code=self.ended.code)
        return Refused(f"the run has ended ({self.ended or 'not started'}): set up again", code="run_ended")

    def do(self, kind: str, fn: Callable[[], Any]) -> Any:
        """Run `fn` as the run's next unit and return what it returns (or raise what it raised)."""
        if self._thread is None or not self._thread.is_alive():
            raise self._why()
        fut = self.plan.submit(kind, fn)
        while True:
            try:
                return fut.result(timeout=0.5)
            except TimeoutError:
                if not self._thread.is_alive() and not fut.done():
                    self._fail_pending()
                    if not fut.done():
                        fut.set_exception(self._why())

    def close(self) -> str:
        """The run's end: done, or why it ended before."""
        self.plan.close()
        if self._thread is not None:
            self._thread.join(60)
        self.engine.stop()
        return self.ended if isinstance(self.ended, str) else f"ended: {self.ended}"
