"""The CEID engine: space, Frechet, strategies, the suggest command, and bad input."""

from __future__ import annotations

import subprocess
import sys

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from rainbot.optimiser.objectives import frechet, spectrum_curve
from rainbot.optimiser.optimiser import WAVELENGTHS, Optimiser
from rainbot.optimiser.space import Space
from rainbot.shared.errors import BadInput


def test_published_space_has_435_points():
    sp = Space.load()
    assert len(sp) == 435
    assert sp.points.min() == 1 and sp.points.max() == 5 and sp.points.sum(axis=1).max() == 13


def test_frechet_recurrence_known_values():
    p = np.array([[0.0, 0.0], [1.0, 0.0], [2.0, 0.0]])
    q = np.array([[0.0, 1.0], [2.0, 1.0]])
    # every coupling must pair (1,0) with one of q's points: distance sqrt(2)
    assert frechet(p, q) == pytest.approx(np.sqrt(2))
    assert frechet(p, p) == 0.0


@settings(max_examples=200, deadline=None)
@given(st.lists(st.floats(0, 1), min_size=8, max_size=8), st.lists(st.floats(0, 1), min_size=8, max_size=8))
def test_frechet_equals_largest_channel_difference_on_nm_grid(a, b):
    d = frechet(spectrum_curve(WAVELENGTHS, a), spectrum_curve(WAVELENGTHS, b))
    assert d == pytest.approx(max(abs(x - y) for x, y in zip(a, b, strict=True)), abs=1e-12)


def test_strategies_reproducible_feasible_and_unrepeated():
    sp = Space.load()
    for strat in ("ceid", "random", "grid"):
        a, b = Optimiser(sp, strat, seed=3), Optimiser(sp, strat, seed=3)
        seen = set()
        for _ in range(4):
            ba, bb = a.ask(4), b.ask(4)
            assert ba == bb
            for c in ba:
                sp.check(c)
                assert c not in seen
                seen.add(c)
                v = float(np.abs(np.array(c) - [4, 3, 4, 2]).sum())
                a.tell(c, v)
                b.tell(c, v)


def test_bad_tells_are_refused_and_change_nothing():
    opt = Optimiser(Space.load(), "ceid")
    opt.tell((1, 1, 1, 1), 0.5)
    for cand, value, match in [((6, 1, 1, 1), 0.1, "vR=6 is outside 1..5"),
                               ((5, 5, 5, 1), 0.1, "violates constraints"),
                               ((1, 1, 1, 2), float("nan"), "finite"),
                               ((1, 1, 1, 1), 0.2, "duplicate"),
                               ((1, 1, 1), 0.2, "expected 4 values")]:
        with pytest.raises(BadInput, match=match):
            opt.tell(cand, value)
    assert len(opt.history) == 1


def test_a_candidate_is_reported_against_the_constraint_it_breaks():
    from rainbot.optimiser.space import SpaceSpec

    spec = SpaceSpec.model_validate({
        "variables": [{"name": "a", "low": 0, "high": 5}, {"name": "b", "low": 0, "high": 5}],
        "constraints": [{"coefficients": {"a": 1}, "op": "<=", "rhs": 3},
                        {"coefficients": {"a": 1, "b": 1}, "op": "<=", "rhs": 4}]})
    space = Space.from_spec(spec)
    with pytest.raises(BadInput, match=r"violates constraints\[1\]: 1\*a \+ 1\*b = 6, must be <= 4"):
        space.check((3, 3))  # a <= 3 holds: constraint 0 is not the one broken
    with pytest.raises(BadInput, match=r"violates constraints\[0\]: 1\*a = 4"):
        space.check((4, 0))


def test_ceid_finds_optimum_with_physics_surrogate():
    """On an exactly Beer-Lambert world, the physics surrogate pins the optimum quickly."""
    sp = Space.load()
    rng = np.random.default_rng(0)
    basis = rng.uniform(0.05, 1.5, size=(4, 8))
    basis[3] = 0.0  # water absorbs nothing

    def spectrum(x):
        f = np.array(x, float) / sum(x)
        return 10 ** -(f @ basis)

    target = spectrum((4, 3, 4, 2))
    opt = Optimiser(sp, "ceid", seed=1, target=target.tolist())
    while len(opt.history) < 16:
        for c in opt.ask(4):
            s = spectrum(c) + rng.normal(0, 0.002, 8)
            opt.tell(c, float(np.abs(s - target).max()), s.tolist())
    assert opt.best.candidate == (4, 3, 4, 2)


def test_the_values_model_warps_its_inputs_only_where_the_evidence_asks():
    """Transmission-like values (fastest where an input is small) get their low end stretched; values
    that change fastest at the high end are left unwarped."""
    from rainbot.optimiser.gp import GP

    rng = np.random.default_rng(0)
    for _ in range(3):
        x = rng.uniform(0, 1, (24, 2))
        assert GP().fit(x, 10.0 ** (-3 * x[:, 0] - 2 * x[:, 1])).warp_c > 0
        assert GP().fit(x, 10.0 ** (1.5 * x[:, 0] + x[:, 1])).warp_c == 0


def test_the_per_input_scales_shrink_the_inputs_the_values_do_not_depend_on():
    """Values that change with x0 fast, x1 slowly and x2 not at all: the scales rank them so and none
    leaves the clip; constant values still give finite scales."""
    from rainbot.optimiser.gp import ARD_CLIP, ard_scales

    rng = np.random.default_rng(4)
    for _ in range(3):
        x = rng.uniform(0, 1, (20, 3))
        scales = ard_scales(x, np.sin(4 * x[:, 0]) + 0.3 * x[:, 1])
        assert scales[0] > scales[1] > scales[2]
        assert (scales <= ARD_CLIP + 1e-12).all() and (scales >= 1 / ARD_CLIP - 1e-12).all()
    assert np.isfinite(ard_scales(x, np.zeros(len(x)))).all()


def test_the_optimistic_gain_says_when_no_candidate_left_can_beat_the_best():
    """The early stop's signal: unknown during the initial design, large while the optimum is not yet
    found, within the noise once it is (on an exactly Beer-Lambert world with 0.002 measurement noise)."""
    sp = Space.load()
    rng = np.random.default_rng(0)
    basis = rng.uniform(0.05, 1.5, size=(4, 8))
    basis[3] = 0.0

    def spectrum(x):
        return 10 ** -((np.array(x, float) / sum(x)) @ basis)

    target = spectrum((4, 3, 4, 2))
    opt = Optimiser(sp, "ceid", seed=1, target=target.tolist())
    gains = []
    while len(opt.history) < 24:
        gains.append(opt.optimistic_gain())
        for c in opt.ask(4):
            s = spectrum(c) + rng.normal(0, 0.002, 8)
            opt.tell(c, float(np.abs(s - target).max()), s.tolist())
    assert gains[:2] == [None, None]  # the initial design: no model yet
    assert gains[2] > 0.01  # the optimum not yet measured: the model sees room
    assert opt.best.candidate == (4, 3, 4, 2)
    assert opt.optimistic_gain() < 0.01  # found: nothing left can beat it by more than a few noise SDs


@pytest.mark.slow  # a CLI process per step (the fast tier keeps the in-process suggest tests)
def test_suggest_cli_initial_design_then_resume(tmp_path):
    run = lambda *a: subprocess.run([sys.executable, "-m", "rainbot", "ceid", "suggest", *a],  # noqa: E731
                                    capture_output=True, text=True, timeout=60)
    first = run("--n", "4", "--seed", "5", "--observations", str(tmp_path / "missing.csv"))
    assert first.returncode == 0, first.stderr
    lines = first.stdout.strip().splitlines()
    assert lines[0] == "vR,vY,vB,vW" and len(lines) == 5
    assert run("--n", "4", "--seed", "5").stdout == first.stdout  # same seed, same batch
    obs = tmp_path / "obs.csv"
    obs.write_text("vR,vY,vB,vW,value\n" + "".join(f"{r},0.{i + 1}\n" for i, r in enumerate(lines[1:])))
    nxt = run("--n", "4", "--seed", "5", "--observations", str(obs))
    assert nxt.returncode == 0
    assert not set(nxt.stdout.splitlines()[1:]) & set(lines[1:])
    obs.write_text("vR,vY,vB,vW,value\n1,1,1,9,0.3\n")
    bad = run("--observations", str(obs))
    assert bad.returncode == 2 and "vW=9 is outside 1..5" in bad.stderr


@pytest.mark.slow  # CLI processes
def test_suggest_cli_with_spectra_uses_the_forward_model_and_the_given_objective(tmp_path):
    run = lambda *a: subprocess.run([sys.executable, "-m", "rainbot", "ceid", "suggest", *a],  # noqa: E731
                                    capture_output=True, text=True, timeout=60)
    basis = np.random.default_rng(0).uniform(0.05, 1.5, size=(4, 8))
    basis[3] = 0.0
    spectrum = lambda c: 10 ** -((np.array(c, float) / sum(c)) @ basis)  # noqa: E731
    goal = spectrum((4, 3, 4, 2))
    cols = ",".join(f"s{w}" for w in WAVELENGTHS)
    (tmp_path / "target.csv").write_text(cols + "\n" + ",".join(f"{v:.6f}" for v in goal) + "\n")
    design = run("--n", "8", "--seed", "3").stdout.strip().splitlines()[1:]
    assert "4,3,4,2" not in design
    rows = []
    for line in design:
        c = [int(v) for v in line.split(",")]
        s = spectrum(c)
        rows.append(f"{line},{np.linalg.norm(s - goal):.6f}," + ",".join(f"{v:.6f}" for v in s))
    (tmp_path / "obs.csv").write_text(f"vR,vY,vB,vW,value,{cols}\n" + "\n".join(rows) + "\n")
    args = ("--seed", "3", "--observations", str(tmp_path / "obs.csv"), "--target", str(tmp_path / "target.csv"))
    nxt = run(*args, "--objective", "l2")
    assert nxt.returncode == 0, nxt.stderr
    batch = {tuple(int(v) for v in r.split(",")) for r in nxt.stdout.strip().splitlines()[1:]}
    assert len(batch) == 4 and (4, 3, 4, 2) in batch  # an exact Beer-Lambert world: found in the first model batch
    bad = run(*args, "--objective", "l3")
    assert bad.returncode == 2 and "invalid choice: 'l3'" in bad.stderr


def test_pool_spaces_use_the_proportion_model_only_when_declared_a_mixture(tmp_path):
    pool = tmp_path / "pool.csv"
    pool.write_text("a,b\n1,1\n2,2\n1,3\n3,1\n")
    plain = Space.pool(pool)
    assert not plain.mixture and not Optimiser(plain, "ceid").physics
    mix = Space.pool(pool, mixture=True)
    opt = Optimiser(mix, "ceid", seed=0, n_init=1)
    assert opt.physics and Space.load().mixture
    opt.tell((1, 1), 0.5)
    assert (2, 2) not in opt.ask(3)  # 2/2 is 1/1's optical twin: never worth an experiment
    zero = tmp_path / "zero.csv"
    zero.write_text("a,b\n0,0\n1,1\n")
    with pytest.raises(BadInput, match="a mixture needs some liquid"):
        Space.pool(zero, mixture=True)


def test_a_campaign_file_names_exactly_one_target(tmp_path):
    from rainbot.lab.plans.campaign.campaign import load_campaign

    for body in ("budget = 8\n", "target_formulation = [4, 3, 4, 2]\ntarget_spectrum = [0.1, 0.2]\n"):
        f = tmp_path / "c.toml"
        f.write_text(body)
        with pytest.raises(BadInput, match="exactly one of target_formulation or target_spectrum"):
            load_campaign(f)
    f.write_text("target_formulation = [4, 3, 4, 2]\n")
    assert load_campaign(f).target_formulation == [4, 3, 4, 2]
