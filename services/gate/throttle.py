"""Failed logins, per name and per source: a few free, then each wait twice the last.

After `free` failures in a row a key (an operator's name, a browser's address) may try again only after
`first_s`, then 2x, 4x ... up to `max_s`; an attempt inside the wait is refused without checking the
password (the right one too: otherwise the wait would tell a guesser nothing), and a success clears the
key. With the defaults a name gets at most 7 tries in its first minute and about 1 in 5 minutes after.
Nothing here is ever asked of an E-STOP or a pause: a stop needs no login.
"""

from __future__ import annotations

import threading
import time
from collections import OrderedDict
from collections.abc import Callable
from dataclasses import dataclass

KEPT = 10_000  # keys remembered at most (the oldest forgotten first): guessing many names costs memory, not more


@dataclass
class _Failures:
    count: int = 0
    until: float = 0.0  # monotonic time before which the key is refused unchecked


class Throttle:
    def __init__(self, free: int = 3, first_s: float = 2.0, max_s: float = 300.0,
                 clock: Callable[[], float] = time.monotonic) -> None:
        self.free, self.first_s, self.max_s, self.clock = free, first_s, max_s, clock
        self._keys: OrderedDict[str, _Failures] = OrderedDict()
        self._lock = threading.Lock()

    def wait_s(self, *keys: str) -> float:
        """Seconds until every one of `keys` may try again (0: now)."""
        now = self.clock()
        with self._lock:
            waits = [f.until - now for k in keys if (f := self._keys.get(k)) is not None]
        return max([0.0, *waits])

    def failed(self, *keys: str) -> None:
        now = self.clock()
        with self._lock:
            for k in keys:
                f = self._keys.pop(k, None) or _Failures()
                f.count += 1
                if f.count >= self.free:
                    f.until = now + min(self.max_s, self.first_s * 2 ** (f.count - self.free))
                self._keys[k] = f
            while len(self._keys) > KEPT:
                self._keys.popitem(last=False)

    def succeeded(self, *keys: str) -> None:
        with self._lock:
            for k in keys:
                self._keys.pop(k, None)
