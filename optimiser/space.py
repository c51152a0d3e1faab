"""Search spaces: named integer variables with bounds and linear constraints, enumerated exactly; or a pool."""

from __future__ import annotations

import csv
import itertools
from importlib import resources
from pathlib import Path
from typing import Literal

import numpy as np
from pydantic import Field, model_validator

from ..shared.errors import BadInput
from ..shared.model import Model, read_toml, validate

MAX_POINTS = 2_000_000


class Variable(Model):
    name: str = Field(pattern=r"^[A-Za-z_][A-Za-z0-9_]*$")
    low: int
    high: int

    @model_validator(mode="after")
    def _order(self) -> Variable:
        if self.low > self.high:
            raise ValueError("low must be <= high")
        return self


class Constraint(Model):
    coefficients: dict[str, float]
    op: Literal["<=", ">=", "=="]
    rhs: float

    def lhs(self, names: list[str], values: np.ndarray) -> np.ndarray:
        """The weighted sum, per row of `values` (columns in `names` order)."""
        return sum(values[..., names.index(n)] * w for n, w in self.coefficients.items())

    def holds(self, lhs: np.ndarray) -> np.ndarray:
        eps = 1e-9
        return {"<=": lhs <= self.rhs + eps, ">=": lhs >= self.rhs - eps, "==": np.abs(lhs - self.rhs) < eps}[self.op]


class SpaceSpec(Model):
    variables: list[Variable] = Field(min_length=1)
    constraints: list[Constraint] = Field(default_factory=list)
    # The variables are volumes of liquids mixed together: the optics depend on their proportions only,
    # which the physics-informed surrogate uses (Beer-Lambert in the fractions).
    mixture: bool = False


class Space:
    """The feasible candidates as an (N, d) integer array, in a fixed (lexicographic) order."""

    def __init__(self, names: list[str], points: np.ndarray, spec: SpaceSpec | None = None,
                 mixture: bool | None = None) -> None:
        if len(points) == 0:
            raise BadInput("space: no feasible candidate", field="constraints")
        self.names = names
        self.points = np.asarray(points, dtype=int)
        self.spec = spec
        self.mixture = bool(spec.mixture if mixture is None and spec is not None else mixture)
        if self.mixture and (self.points <= 0).all(axis=1).any():
            raise BadInput("space: a mixture needs some liquid in every candidate (a row of zeros)", field="mixture")
        self.index = {tuple(p): i for i, p in enumerate(self.points.tolist())}
        lo, hi = self.points.min(axis=0), self.points.max(axis=0)
        self.unit = (self.points - lo) / np.where(hi > lo, hi - lo, 1)  # scaled to [0, 1] for distances

    def __len__(self) -> int:
        return len(self.points)

    @classmethod
    def from_spec(cls, spec: SpaceSpec, source: str = "space") -> Space:
        names = [v.name for v in spec.variables]
        if len(set(names)) != len(names):
            raise BadInput(f"{source}: duplicate variable names", field="variables")
        size = int(np.prod([v.high - v.low + 1 for v in spec.variables], dtype=float))
        if size > MAX_POINTS:
            raise BadInput(f"{source}: {size} grid points exceed the limit {MAX_POINTS}", field="variables")
        grid = np.array(list(itertools.product(*[range(v.low, v.high + 1) for v in spec.variables])), dtype=int)
        ok = np.ones(len(grid), dtype=bool)
        for i, c in enumerate(spec.constraints):
            unknown = set(c.coefficients) - set(names)
            if unknown:
                raise BadInput(f"{source}: constraints[{i}] names unknown variables {sorted(unknown)}",
                               field=f"constraints[{i}]")
            ok &= c.holds(c.lhs(names, grid))
        return cls(names, grid[ok], spec)

    @classmethod
    def load(cls, path: str | Path | None = None) -> Space:
        p = Path(path) if path else published_space_path()
        return cls.from_spec(validate(SpaceSpec, read_toml(p), str(p)), str(p))

    @classmethod
    def pool(cls, path: str | Path, mixture: bool = False) -> Space:
        """Candidates as rows of a CSV (header = variable names, integer values)."""
        p = Path(path)
        try:
            rows = list(csv.reader(p.open()))
        except FileNotFoundError as exc:
            raise BadInput(f"{p}: file not found", field=str(p)) from exc
        if not rows:
            raise BadInput(f"{p}: empty pool", field="header")
        names = [h.strip() for h in rows[0]]
        pts = []
        for i, r in enumerate(rows[1:], start=2):
            if len(r) != len(names):
                raise BadInput(f"{p}: row {i}: expected {len(names)} values, got {len(r)}", field=f"row {i}")
            try:
                pts.append([int(x) for x in r])
            except ValueError as exc:
                raise BadInput(f"{p}: row {i}: values must be integers ({exc})", field=f"row {i}") from exc
        return cls(names, np.array(pts, dtype=int), mixture=mixture)

    def check(self, candidate: tuple[int, ...] | list[int], where: str = "candidate") -> int:
        """The index of a feasible candidate, or an error naming the rule it breaks."""
        c = tuple(int(x) for x in candidate)
        if len(c) != len(self.names):
            raise BadInput(f"{where}: expected {len(self.names)} values ({', '.join(self.names)}), got {len(c)}",
                           field=where)
        if c in self.index:
            return self.index[c]
        if self.spec is not None:
            for v, x in zip(self.spec.variables, c, strict=True):
                if not v.low <= x <= v.high:
                    raise BadInput(f"{where}: {v.name}={x} is outside {v.low}..{v.high}", field=where)
            for i, con in enumerate(self.spec.constraints):
                lhs = float(con.lhs(self.names, np.array(c)))
                if not con.holds(np.array(lhs)):
                    terms = " + ".join(f"{w:g}*{n}" for n, w in con.coefficients.items())
                    raise BadInput(f"{where}: violates constraints[{i}]: {terms} = {lhs:g}, must be {con.op} "
                                   f"{con.rhs:g}", field=where)
        raise BadInput(f"{where}: {c} is not in the candidate pool", field=where)


def published_space_path() -> Path:
    return Path(str(resources.files("rainbot.optimiser") / "spaces" / "published.toml"))
