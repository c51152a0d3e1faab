"""The person at the bench: told what happens, asked what they saw. On a terminal, or their answers scripted
in a file (keys as the questions print them), for a rehearsed bring-up or a test."""

from __future__ import annotations

import sys
import tomllib
from collections.abc import Sequence
from pathlib import Path
from typing import Protocol, TextIO

from ..shared.errors import BadInput

ASKS = 5  # a terminal asks again this often for an answer it cannot take, then gives up


class NoAnswer(BadInput):
    """The person gave no answer the question can take."""


class Person(Protocol):
    def say(self, text: str) -> None: ...

    def ask(self, key: str, question: str, choices: Sequence[str] | None = None, default: str | None = None) -> str:
        """An answer: one of `choices` (when given), else free text for the step to parse."""
        ...


def take(key: str, answer: str, choices: Sequence[str] | None) -> str:
    answer = answer.strip()
    if choices is None:
        if not answer:
            raise NoAnswer(f"{key}: an answer is needed", field=key)
        return answer
    match = [c for c in choices if c.lower() == answer.lower()]
    if not match:
        raise NoAnswer(f"{key}: {answer!r} is not one of {', '.join(choices)}", field=key)
    return match[0]


class Terminal:
    """Questions on a terminal; an empty line takes the default where the question has one."""

    def __init__(self, out: TextIO = sys.stdout, inp: TextIO = sys.stdin) -> None:
        self.out, self.inp = out, inp

    def say(self, text: str) -> None:
        print(text, file=self.out, flush=True)

    def ask(self, key: str, question: str, choices: Sequence[str] | None = None, default: str | None = None) -> str:
        shown = f" [{' / '.join(choices)}]" if choices else ""
        shown += f" (Enter: {default})" if default else ""
        for _ in range(ASKS):
            print(f"{question}{shown}\n  {key}> ", end="", file=self.out, flush=True)
            line = self.inp.readline()
            if not line:  # no stdin left: a default, or nobody to answer
                if default is not None:
                    return default
                raise NoAnswer(f"{key}: no answer (standard input ended)", field=key)
            if not line.strip() and default is not None:
                return default
            try:
                return take(key, line, choices)
            except NoAnswer as exc:
                self.say(f"  {exc.message}")
        raise NoAnswer(f"{key}: no answer it can take in {ASKS} tries", field=key)


class Scripted:
    """Answers from a file, `[answers]` keyed as the questions are; a question the file does not answer takes its
    default, and one without a default stops the bring-up, naming the key."""

    def __init__(self, answers: dict[str, str], out: TextIO = sys.stdout) -> None:
        self.answers, self.out = answers, out

    @classmethod
    def load(cls, path: str | Path, out: TextIO = sys.stdout) -> Scripted:
        try:
            data = tomllib.loads(Path(path).read_text())
        except (OSError, tomllib.TOMLDecodeError) as exc:
            raise BadInput(f"--answers {path}: {exc}", field="answers") from None
        answers = data.get("answers", {})
        bad = [k for k, v in answers.items() if not isinstance(v, str)] if isinstance(answers, dict) else ["answers"]
        if bad or set(data) - {"answers"}:
            raise BadInput(f"--answers {path}: an [answers] table of strings (not: {', '.join(bad or set(data))})",
                           field="answers")
        return cls(answers, out)

    def say(self, text: str) -> None:
        print(text, file=self.out, flush=True)

    def ask(self, key: str, question: str, choices: Sequence[str] | None = None, default: str | None = None) -> str:
        if key in self.answers:
            answer = take(key, self.answers[key], choices)
        elif default is not None:
            answer = default
        else:
            raise NoAnswer(f"{key}: the answers file does not answer {question!r}", field=key)
        self.say(f"{question}\n  {key}> {answer}")
        return answer
