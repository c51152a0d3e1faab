"""The bring-up at the console page: `rainbot-svc doctor --console` puts the doctor on the bus as the `doctor`
service. Its state holds the question waiting (key, text, choices) and what it said last; the page answers with
the `answer` verb, which an operator may send (through the gate on a secured bench). The terminal shows the same."""

from __future__ import annotations

import queue
import sys
from collections import deque
from collections.abc import Sequence
from typing import Any, TextIO

from pydantic import Field

from ..shared import messages as m
from ..shared.config import BenchConfig
from ..shared.errors import Refused
from ..shared.service import Context, Service, command
from .person import NoAnswer, take

SAID_KEPT = 40  # lines of what the doctor said, in its state for a page that opens mid-way
WAIT_S = 3600.0  # a question unanswered this long ends the sitting (what passed stays passed)


class Answer(m.Args):
    key: str = Field(min_length=1, max_length=80, pattern=r"^[a-z0-9_.]+$", description="the question's key")
    answer: str = Field(min_length=1, max_length=64)


class Desk(Service):
    name = "doctor"
    actuator = False

    def __init__(self, config: BenchConfig) -> None:
        super().__init__(config)
        self.question: dict[str, Any] | None = None
        self.said: deque[str] = deque(maxlen=SAID_KEPT)
        self.answers: queue.Queue[str] = queue.Queue()

    def state_data(self) -> dict[str, Any]:
        return {"question": self.question, "said": list(self.said)}

    @command("answer", Answer, motion=False)
    def answer(self, args: Answer, ctx: Context) -> dict[str, Any]:
        """The person's answer to the question waiting (refused for any other, or one not among its choices)."""
        q = self.question
        if q is None:
            raise Refused("no question is waiting", code="no_question")
        if args.key != q["key"]:
            raise Refused(f"args.key: the question waiting is {q['key']!r}, not {args.key!r}", code="not_asked")
        got = take(args.key, args.answer, q["choices"])
        self.question = None  # taken once: a second page's answer to it is refused
        self.answers.put(got)
        self.ask_publish()
        return {"key": args.key, "answer": got}


class AtConsole:
    """The person at the console page (the terminal shows what they are asked and what they answered)."""

    def __init__(self, desk: Desk, out: TextIO = sys.stdout) -> None:
        self.desk, self.out = desk, out

    def say(self, text: str) -> None:
        print(text, file=self.out, flush=True)
        self.desk.said.append(text)
        self.desk.publish_state()  # now: the last thing said (the report) is on the bus before the desk closes

    def ask(self, key: str, question: str, choices: Sequence[str] | None = None, default: str | None = None) -> str:
        self.desk.question = {"key": key, "text": question, "choices": list(choices) if choices else None,
                              "default": default}
        self.desk.publish_state()
        print(f"{question} (answer at the console)\n  {key}> ", end="", file=self.out, flush=True)
        try:
            got = self.desk.answers.get(timeout=WAIT_S)
        except queue.Empty:
            raise NoAnswer(f"{key}: no answer from the console in {WAIT_S:g} s", field=key) from None
        finally:
            self.desk.question = None
            self.desk.ask_publish()
        print(got, file=self.out, flush=True)
        self.desk.said.append(f"{question} {got}")
        return got
