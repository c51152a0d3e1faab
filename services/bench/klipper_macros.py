"""The simulated printer's gcode macros, rendered as klippy renders them (Jinja2 with `{ }` expressions).

A macro's template sees `printer` (the status objects), `params` / `rawparams` and the `action_*`
functions; what it renders is run as G-code lines. So the macros in rainbot.cfg (and the transcripts'
REPORT_LIMITS / REPORT_INFO) answer on the simulator exactly as their text makes real klippy answer.
"""

from __future__ import annotations

from collections.abc import Callable, Mapping
from typing import Any

import jinja2


class Coord(tuple):
    """klippy's toolhead coordinates: a tuple (x, y, z, e) whose parts are also attributes."""

    def __new__(cls, x: float, y: float, z: float, e: float = 0.0) -> Coord:
        return super().__new__(cls, (x, y, z, e))

    x = property(lambda self: self[0])
    y = property(lambda self: self[1])
    z = property(lambda self: self[2])
    e = property(lambda self: self[3])


class MacroError(Exception):
    """A macro failed to render (action_raise_error, or a template error): klippy reports it as `!!`."""


class Macros:
    def __init__(self, templates: Mapping[str, str]) -> None:
        self._env = jinja2.Environment("{%", "%}", "{", "}", extensions=["jinja2.ext.do"])
        self._compiled: dict[str, jinja2.Template] = {}
        for name, text in templates.items():
            try:
                self._compiled[name.upper()] = self._env.from_string(text)
            except jinja2.TemplateSyntaxError as exc:
                raise ValueError(f"Error loading template 'gcode_macro {name}:gcode': {exc}") from exc

    @property
    def names(self) -> list[str]:
        return sorted(self._compiled)

    def __contains__(self, name: str) -> bool:
        return name.upper() in self._compiled

    def render(self, name: str, status: Mapping[str, Any], params: dict[str, str], rawparams: str,
               respond_info: Callable[[str], None]) -> list[str]:
        """The G-code lines the macro expands to; `respond_info` receives action_respond_info's text."""

        def action_respond_info(msg: str) -> str:
            respond_info(str(msg))
            return ""

        def action_raise_error(msg: str) -> str:
            raise MacroError(str(msg))

        context = {"printer": status, "params": params, "rawparams": rawparams,
                   "action_respond_info": action_respond_info, "action_raise_error": action_raise_error,
                   "action_emergency_stop": lambda msg="action_emergency_stop": action_raise_error(msg)}
        try:
            text = self._compiled[name.upper()].render(context)
        except MacroError:
            raise
        except Exception as exc:  # klippy: "Error evaluating 'gcode_macro X:gcode': <reason>"
            raise MacroError(f"Error evaluating 'gcode_macro {name}:gcode': {type(exc).__name__}: {exc}") from exc
        return [ln.strip() for ln in text.splitlines() if ln.strip()]
