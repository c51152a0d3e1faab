"""The twin's one rendering path: bus samples (live, from a log, or replayed) into a Rerun scene.

Static, once: the printer's working volume, the bed and the deck's labware as shapes (tubes, vessel,
wells, each tip of a rack), the sensor and what it looks at. Live: the carriage and, on a printer whose
bed moves in Y (the Neptune 4), the bed with everything on it, as transforms; the tip and the liquid it
holds, every well's liquid level and colour from the tracked deck, the tip's trail over the deck, the
commanded beside the reported position; time series (gantry X/Y/Z, each sensor channel, the
campaign's value and best, relays); the target and latest spectra as bars; an event log.
Everything is stamped with the sample's own time (its Zenoh timestamp), so replays draw as live.
"""

from __future__ import annotations

import json
from collections import deque
from typing import Any

import numpy as np
import rerun as rr
import rerun.blueprint as rrb

from ...shared.clock import Clock
from ...shared.deck import Deck, DeckSpec, Labware, Well
from ...shared.errors import RainbotError
from ...shared.identity import FORGERIES
from ...shared.registry import twin_drawer
from .gather import Gathered

TIMELINE = "bench_time"
TRAIL = 400  # positions kept in the tip's trail
GANTRY_DRAW_S = 0.02  # the gantry's 25 Hz drawn in full; a faster stream at most 50 per second
# The trail (its whole polyline each time) and the commanded point at most once a second between them: a
# gantry making four short moves a second would otherwise send the viewer eight chunks a second for them.
PATH_DRAW_S = 1.0
TIP_LENGTH_MM = 50.0
TIP_FULL_UL = 1000.0
GREY = (170, 170, 170)
PLOT_WINDOW_S = 60.0
# A live viewer's server keeps only the last few seconds (viewer.SERVER_MEMORY): what changes seldom (liquid
# levels, used tips, the tip, the commanded point) is drawn again this often, so a viewer opened late has it.
KEYFRAME_S = 10.0


def plot(origin: str, name: str) -> rrb.TimeSeriesView:
    """A fast stream's plot: the last PLOT_WINDOW_S before the cursor (all of it would be drawn every frame)."""
    return rrb.TimeSeriesView(origin=origin, name=name, time_ranges=rrb.VisibleTimeRange(
        TIMELINE, start=rrb.TimeRangeBoundary.cursor_relative(seconds=-PLOT_WINDOW_S),
        end=rrb.TimeRangeBoundary.cursor_relative()))


def stream_plots(root: str = "") -> list[rrb.View]:
    """The plots both layouts show: the gantry's axes, the sensor's channels, the campaign's distances."""
    return [plot(f"{root}plots/gantry", "gantry X/Y/Z (mm)"), plot(f"{root}plots/sensor", "sensor channels (counts)"),
            rrb.TimeSeriesView(origin=f"{root}plots/ceid", name="campaign: distance and best")]


def bench_view(root: str = "") -> rrb.Spatial3DView:
    """The bench in 3D on a plain background without the ground grid: software WebGL fills every pixel of a
    gradient and a grid each frame, and its frame rate bounds how fast the viewer takes data in."""
    return rrb.Spatial3DView(origin=f"{root}bench", name="bench", line_grid=False,
                             background=rrb.Background(kind="SolidColor", color=(32, 34, 40)))


def bench_layout(root: str = "", name: str | None = None, camera: bool = True) -> rrb.Container:
    """One bench: in 3D, the plots beside it in tabs (one shown at a time: software WebGL draws a frame or two a
    second at a laptop's size, and every view drawn slows what the viewer takes in), the event log under them
    (`root`: a fleet's `<cell>/`); the camera's panels only on a bench with a camera."""
    scene = bench_view(root)
    plots: list[rrb.View | rrb.Container] = [
        *stream_plots(root),
        rrb.Vertical(rrb.BarChartView(origin=f"{root}spectra/target", name="target spectrum"),
                     rrb.BarChartView(origin=f"{root}spectra/latest", name="latest spectrum"), name="spectra"),
        plot(f"{root}plots/relays", "relays"),
    ]
    if camera:
        plots.insert(0, rrb.Vertical(rrb.Spatial2DView(origin=f"{root}camera", name="camera"),
                                     plot(f"{root}plots/camera", "camera: commanded vs measured (mm)"),
                                     name="camera"))
    return rrb.Horizontal(
        scene,
        rrb.Vertical(rrb.Tabs(*plots, active_tab=0), rrb.TextLogView(origin=f"{root}events", name="events"),
                     row_shares=[3, 2]),
        column_shares=[3, 2],
        name=name,
    )


def phone_layout(root: str = "", name: str | None = None, camera: bool = True) -> rrb.Container:
    """One bench on a phone's narrow screen: the 3D scene large with the last events under it, and the plots
    (and the camera) each one tap away in tabs of their own."""
    plots = rrb.Vertical(
        *stream_plots(root),
        rrb.BarChartView(origin=f"{root}spectra/latest", name="latest spectrum"),
        name="plots",
    )
    tabs: list[rrb.View | rrb.Container] = [
        rrb.Vertical(bench_view(root),
                     rrb.TextLogView(origin=f"{root}events", name="events"), row_shares=[3, 1], name="bench"),
        plots,
    ]
    if camera:
        tabs.append(rrb.Vertical(rrb.Spatial2DView(origin=f"{root}camera", name="camera"),
                                 plot(f"{root}plots/camera", "camera vs commanded (mm)"),
                                 name="camera"))
    return rrb.Tabs(*tabs, active_tab=0, name=name)


def blueprint(cells: list[str] | None = None, live: bool = False, camera: bool = True,
              phone: bool = False) -> rrb.Blueprint:
    """What a newcomer sees: one bench; for a fleet, an overview tab (every cell's campaign, progress and
    status, the fleet's stops and faults) and a tab per cell; `phone`: each bench as phone_layout. Live, the
    time cursor follows the newest data (scrubbing back is the person's; the time panel's follow button
    returns); a recording opens paused."""
    # Live, and on a phone, the time panel is its one row of controls (the follow button and the time slider
    # among them; expanding it is one click): the scene keeps the height, and software WebGL is not asked to
    # draw every stream's events each frame. A replay opens with it expanded, for scrubbing.
    panel = rrb.TimePanel(timeline=TIMELINE, play_state="following" if live else "paused",
                          state="collapsed" if phone or live else None)
    layout = phone_layout if phone else bench_layout
    if cells is None:
        return rrb.Blueprint(layout(camera=camera), panel, collapse_panels=True)
    overview = rrb.Horizontal(
        rrb.Vertical(rrb.TimeSeriesView(origin="fleet/best", name="best distance per cell"),
                     rrb.TimeSeriesView(origin="fleet/progress", name="run progress per cell")),
        rrb.Vertical(rrb.TextDocumentView(origin="fleet/status", name="cells"),
                     rrb.TextLogView(origin="fleet/events", name="stops and faults")),
        name="fleet",
    )
    return rrb.Blueprint(rrb.Tabs(overview, *[layout(f"{c}/", c, camera) for c in cells]), panel,
                         collapse_panels=True)


class CellStream:
    """One cell's part of a fleet's recording: the scene draws as for one bench, under `<cell>/`."""

    def __init__(self, rec: rr.RecordingStream, cell: str) -> None:
        self.rec, self.root = rec, f"{cell}/"

    def log(self, path: str, *args: Any, **kw: Any) -> None:
        self.rec.log(self.root + path, *args, **kw)

    def set_time(self, *args: Any, **kw: Any) -> None:
        self.rec.set_time(*args, **kw)

    def send_columns(self, path: str, *args: Any, **kw: Any) -> None:
        self.rec.send_columns(self.root + path, *args, **kw)

    def flush(self, **kw: Any) -> None:
        self.rec.flush(**kw)


def rgb(color: str) -> tuple[int, int, int]:
    c = color.lstrip("#")
    try:
        return (int(c[0:2], 16), int(c[2:4], 16), int(c[4:6], 16)) if len(c) == 6 else GREY
    except ValueError:
        return GREY


def spectrum_rgb(wavelengths: list[float], values: list[float]) -> tuple[int, int, int]:
    """A measured transmission spectrum as a display colour: its mean in the red, green and blue bands."""
    wl, v = np.asarray(wavelengths, float), np.clip(np.asarray(values, float), 0, 1)

    def band(lo: float, hi: float) -> float:
        sel = (wl >= lo) & (wl < hi)
        return float(v[sel].mean()) if sel.any() else 0.5

    return (int(255 * band(580, 720)), int(255 * band(490, 580)), int(255 * band(380, 490)))


class Scene:
    """Draws samples into one RecordingStream. `draw(key, t_ns, data)` for every decoded sample."""

    def __init__(self, rec: rr.RecordingStream, limits: Any, deck_spec: DeckSpec | None,
                 clock: Clock | None = None, bed_axis: str = "y") -> None:
        self.rec, self.limits = rec, limits
        # On a bed slinger the carriage stays at one Y (the bed's mid-travel) and the bed moves under it: the
        # tip over deck Y = y puts the bed (bench/deck, and all on it) at carriage_y - y.
        self.carriage_y = (limits.y.min + limits.y.max) / 2 if bed_axis == "y" else None
        self.clock = clock or Clock()  # device seconds in events (a relay's on-time) to the timeline's seconds
        self.deck: Deck | None = None
        self.colors: dict[str, tuple[int, int, int]] = {}
        self.trail: deque[list[float]] = deque(maxlen=TRAIL)
        self.last_drawn: dict[str, float] = {}  # each throttled stream's last drawing (every())
        self.drawers: dict[str, Any] = {}  # each service's own drawer (its package's `twin`), by name
        self.last_gantry = -1e18
        self.rested_at: list[float] | None = None  # where the gantry last stood still
        self.relays: dict[str, bool] = {}
        self.tip: tuple[bool, float, str | None] | None = None
        self.contents: dict[str, dict[str, float]] = {}
        self.measured: dict[str, tuple[int, int, int]] = {}  # a well's colour from its last measured spectrum
        self.wavelengths: list[float] = []
        self.unknown = 0  # samples of no shape the scene knows (kept in the log, drawn as text)
        self.leases: dict[str, bool] = {}  # each lease holder's last state drawn
        self.line_names: dict[str, tuple[str, ...]] = {}  # plot entities and the names of their lines
        self.last_path = -1e18  # when the trail and the commanded point were last drawn
        self.drawn_to: list[float] | None = None  # the trail's last point drawn
        self.target: list[float] | None = None  # the commanded point (drawn once the path is next drawn)
        self.target_drawn: list[float] | None = None
        self.tips_drawn: dict[str, frozenset[str]] = {}  # each rack's used tips as drawn
        self.used: set[str] = set()  # the deck's used tips
        self.last_keyframe: int | None = None
        self.gathered = Gathered(rec, TIMELINE)  # the plots and the event log, sent once a second
        self.t_ns = 0  # the sample being drawn
        self._draw_volume()
        if deck_spec is not None:
            self.set_deck(deck_spec)

    # ----------------------------------------------------------------- static
    def _draw_volume(self) -> None:
        lim = self.limits
        mins = [lim.x.min, lim.y.min, lim.z.min]
        sizes = [lim.x.max - lim.x.min, lim.y.max - lim.y.min, lim.z.max - lim.z.min]
        self.rec.log("bench/deck/volume", rr.Boxes3D(mins=[mins], sizes=[sizes], colors=[(90, 90, 110)],
                                                fill_mode="MajorWireframe", labels=["working volume"]), static=True)
        self.rec.log("bench/carriage/pipette", rr.Cylinders3D(
            centers=[[0, 0, TIP_LENGTH_MM + 40]], lengths=[80], radii=[8], colors=[(220, 220, 230)]), static=True)
        self.rec.log("bench/deck/bed", rr.Boxes3D(mins=[[mins[0], mins[1], -4]], sizes=[[sizes[0], sizes[1], 4]],
                                                  colors=[(60, 60, 70)], labels=["bed"]), static=True)

    def set_deck(self, spec: DeckSpec) -> None:
        """The labware as shapes (again only when the deck file changed)."""
        if self.deck is not None and self.deck.spec == spec:
            return
        self.deck = Deck(spec, self.limits, source="bus")
        self.tips_drawn = {}
        self.colors = {name: rgb(liq.color) for name, liq in spec.liquids.items()}
        for lw in self.deck.labware.values():
            self._draw_labware(lw)
        self._draw_sensor()
        self.contents = {w.ref: dict(w.contents) for w in self.deck.all_wells() if w.contents}
        self._draw_liquids(set(self.deck.wells))

    def _wells(self, lw: Labware) -> list[Well]:
        assert self.deck is not None
        return list(self.deck.wells[lw.name].values())

    def _shapes(self, path: str, wells: list[Well], heights: list[float], colors: list[Any], *, shrink: float = 1.0,
                label: str | None = None, static: bool = False, **how: Any) -> None:
        """A column per well from its bottom up to `heights`, each of its own opening (a tube rack holds two
        sizes): the round ones as cylinders, the rectangular as boxes (under path/boxes when both)."""
        def pick(i: list[int], values: list[Any]) -> list[Any]:
            return [values[k % len(values)] for k in i]

        centers = [[w.x, w.y, w.z_bottom + h / 2] for w, h in zip(wells, heights, strict=True)]
        round_ = [i for i, w in enumerate(wells) if w.diameter is not None]
        square = [i for i, w in enumerate(wells) if w.diameter is None]
        if round_:
            labels = {"labels": [label] + [""] * (len(round_) - 1)} if label else {}
            self.rec.log(path, rr.Cylinders3D(
                centers=pick(round_, centers), lengths=pick(round_, heights), colors=pick(round_, colors),
                radii=[(wells[i].diameter or 0.0) / 2 * shrink for i in round_], **labels, **how), static=static)
        if square:
            labels = {"labels": [label] + [""] * (len(square) - 1)} if label and not round_ else {}
            sizes = [[*(v * shrink for v in wells[i].size or (0.0, 0.0)), heights[i]] for i in square]
            self.rec.log(f"{path}/boxes" if round_ else path, rr.Boxes3D(
                centers=pick(square, centers), sizes=sizes, colors=pick(square, colors), **labels, **how),
                static=static)

    def _draw_labware(self, lw: Labware) -> None:
        wells = self._wells(lw)
        path = f"bench/deck/{lw.name}"
        if lw.kind == "tiprack":
            x0, y0, x1, y1 = lw.footprint
            low = min(w.z_bottom for w in wells)
            self.rec.log(path, rr.Boxes3D(mins=[[x0, y0, low - 2]], sizes=[[x1 - x0, y1 - y0, 2]],
                                          colors=[(80, 80, 90)], labels=[lw.name]), static=True)
            self._draw_tips(lw)
            return
        outline = (150, 150, 160) if lw.kind != "waste" else (120, 90, 60)
        self._shapes(path, wells, [w.z_top - w.z_bottom for w in wells], [outline], fill_mode="MajorWireframe",
                     label=lw.name, static=True)

    def _draw_tips(self, lw: Labware, used: set[str] | None = None, again: bool = False) -> None:
        wells = self._wells(lw)
        mine = frozenset(w.ref for w in wells) & frozenset(used or ())
        if self.tips_drawn.get(lw.name) == mine and not again:
            return  # a deck message a second: a rack of 96 is drawn again only when a tip was taken or refilled
        self.tips_drawn[lw.name] = mine
        length = lw.tip_length_mm or TIP_LENGTH_MM
        colors = [(60, 60, 60) if w.ref in mine else (235, 235, 225) for w in wells]
        self.rec.log(f"bench/deck/{lw.name}/tips", rr.Cylinders3D(
            centers=[[w.x, w.y, w.z_bottom + length / 2] for w in wells],
            lengths=[length] * len(wells), radii=[2.5] * len(wells), colors=colors))

    def _draw_sensor(self) -> None:
        assert self.deck is not None
        if self.deck.spec.carriage_sensor is not None:
            cs = self.deck.spec.carriage_sensor
            self.rec.log("bench/carriage/sensor", rr.Boxes3D(centers=[[cs.dx, cs.dy, 10]], sizes=[[12, 12, 8]],
                                                             colors=[(40, 160, 90)], labels=["sensor"]), static=True)
            self.rec.log("bench/carriage/sensor/view", rr.Arrows3D(origins=[[cs.dx, cs.dy, 6]], vectors=[[0, 0, -20]],
                                                                   colors=[(40, 160, 90)]), static=True)
        w = self.deck.sensor_vessel()
        if w is not None:
            hx = w.half_extent[0]
            at = [w.x + hx + 12, w.y, w.z_bottom + (w.z_top - w.z_bottom) / 3]
            self.rec.log("bench/deck/sensor", rr.Boxes3D(centers=[at], sizes=[[10, 14, 14]], colors=[(40, 160, 90)],
                                                         labels=["sensor"]), static=True)  # beside its vessel
            self.rec.log("bench/deck/sensor/view", rr.Arrows3D(origins=[at], vectors=[[-(hx + 7), 0, 0]],
                                                               colors=[(40, 160, 90)]), static=True)

    # ----------------------------------------------------------------- live
    def _mix(self, contents: dict[str, float]) -> tuple[int, int, int]:
        total = sum(contents.values())
        if total <= 0:
            return GREY
        acc = np.zeros(3)
        for liquid, ul in contents.items():
            acc += np.array(self.colors.get(liquid, GREY), float) * ul
        return tuple(int(c) for c in acc / total)  # type: ignore[return-value]

    def _draw_liquids(self, labware: set[str]) -> None:
        """Each well's liquid as a solid column: height from its volume, colour from what it holds."""
        assert self.deck is not None
        for name in sorted(labware):
            lw = self.deck.labware[name]
            if lw.kind == "tiprack":
                continue
            wells = self._wells(lw)
            heights, colors = [], []
            for w in wells:
                held = self.contents.get(w.ref, {})
                h = min(sum(held.values()) / w.area_mm2, w.z_top - w.z_bottom) if held else 0.0
                heights.append(max(h, 0.05))  # an empty well keeps a sliver: the entity stays, the level is 0
                colors.append(self.measured.get(w.ref) or (self._mix(held) if held else (240, 240, 240)))
            self._shapes(f"bench/deck/{name}/liquid", wells, heights, colors, shrink=0.96)

    def note_run(self, text: str, level: str = "INFO") -> None:
        """Which run is in hand, as the run service says (services/run/twin.py)."""
        self._event("run", None, "run", text, level)

    def draw_deck(self, d: dict[str, Any]) -> None:
        """The tracked deck as its owner (the run service) put it: the labware's liquid levels, the racks' tips."""
        spec = DeckSpec.model_validate(d["spec"])
        self.set_deck(spec)
        assert self.deck is not None
        new = {ref: {k: float(v) for k, v in c.items()} for ref, c in d["contents"].items()}
        changed = {ref for ref in set(new) | set(self.contents) if new.get(ref) != self.contents.get(ref)}
        for ref in changed:
            self.measured.pop(ref, None)  # its liquid changed since it was measured
        self.contents = new
        labware_of = {w.ref: w.labware for w in self.deck.all_wells()}
        self._draw_liquids({labware_of[ref] for ref in changed if ref in labware_of})
        self.used = set(d["used"])
        for lw in self.deck.of_kind("tiprack"):
            self._draw_tips(lw, self.used)

    def gantry_state(self, d: dict[str, Any], t_s: float) -> None:
        """The carriage (and on a bed slinger the bed) where the gantry says it is, its plot, trail and target."""
        moving = bool(d.get("moving"))
        if t_s - self.last_gantry < GANTRY_DRAW_S and moving:
            return  # drawn often enough; the one that says it stopped always is
        self.last_gantry = t_s
        if d.get("position"):
            x, y, z = (float(v) for v in d["position"])
            if self.carriage_y is None:
                self.rec.log("bench/carriage", rr.Transform3D(translation=[x, y, z]))
            else:  # the bed moves in Y under the carriage
                self.rec.log("bench/carriage", rr.Transform3D(translation=[x, self.carriage_y, z]))
                self.rec.log("bench/deck", rr.Transform3D(translation=[0.0, self.carriage_y - y, 0.0]))
            self.plot_lines("plots/gantry", ("x", "y", "z"), (x, y, z))
            if not self.trail or self.trail[-1] != [x, y, z]:
                self.trail.append([x, y, z])
        if d.get("target"):
            self.target = d["target"]
        self._draw_path(t_s)
        if not moving and d.get("position") and d["position"] != self.rested_at:
            # a motion done goes out now, not at the next chunk cut (a short one may never have said it moved)
            self.rested_at = d["position"]
            self.rec.flush(timeout_sec=0)

    def _draw_path(self, t_s: float | None = None) -> None:
        """The trail and the commanded point where they changed, if the last drawing is PATH_DRAW_S old (or
        at once, t_s None: a quiet bus, or closing)."""
        if t_s is not None and t_s - self.last_path < PATH_DRAW_S:
            return
        if self.trail and self.trail[-1] != self.drawn_to:
            self.drawn_to = self.trail[-1]
            self._draw_trail()
        if self.target is not None and self.target != self.target_drawn:
            self.target_drawn = self.target
            self._draw_target()
        if t_s is not None:
            self.last_path = t_s

    def _draw_trail(self) -> None:
        self.rec.log("bench/deck/trail", rr.LineStrips3D([list(self.trail)], colors=[(255, 120, 40)], radii=[0.6]))

    def _draw_target(self) -> None:
        self.rec.log("bench/deck/commanded", rr.Points3D([self.target], radii=[2.5], colors=[(60, 140, 255)],
                                                         labels=["commanded"]))

    def plot_lines(self, path: str, names: tuple[str, ...], values: tuple[float, ...] | list[float],
                t_ns: int | None = None) -> None:
        """Several plot lines as one entity (one row a sample, not one per line), named once; gathered, at the
        sample's time unless `t_ns` says when."""
        if self.line_names.get(path) != names:
            self.line_names[path] = names
            self.rec.log(path, rr.SeriesLines(names=list(names)), static=True)
        self.gathered.scalar(path, self.t_ns if t_ns is None else t_ns, [float(v) for v in values])

    def plot(self, path: str, value: float) -> None:
        """One plot line's value at the sample's time (gathered)."""
        self.gathered.scalar(path, self.t_ns, [float(value)])

    def _relays_row(self, t_ns: int) -> None:
        """Every relay's on/off as one row of one entity, a line a channel."""
        names = tuple(sorted(self.relays))
        self.plot_lines("plots/relays", names, [1.0 if self.relays[ch] else 0.0 for ch in names], t_ns)

    def pipette_state(self, d: dict[str, Any]) -> None:
        """The tip (on or off, what it holds) and the relays, as the pipette says."""
        tip = (bool(d["tip"]), float(d.get("tip_volume_ul") or 0.0), d.get("tip_liquid"))
        if tip != self.tip:
            self.tip = tip
            self._draw_tip()
        relays = {str(ch): bool(on) for ch, on in (d.get("relays") or {}).items()}
        if any(self.relays.get(ch) != on for ch, on in relays.items()):
            self.relays.update(relays)
            self._relays_row(self.t_ns)

    def _draw_tip(self) -> None:
        assert self.tip is not None
        present, ul, liquid = self.tip
        if not present:
            self.rec.log("bench/carriage/tip", rr.Clear(recursive=True))
            return
        self.rec.log("bench/carriage/tip", rr.Cylinders3D(
            centers=[[0, 0, TIP_LENGTH_MM / 2]], lengths=[TIP_LENGTH_MM], radii=[3.0],
            colors=[(235, 235, 225, 120)], fill_mode="MajorWireframe"))
        h = TIP_LENGTH_MM * 0.8 * min(ul / TIP_FULL_UL, 1.0)
        color = self._mix({str(liquid): ul}) if liquid else GREY
        self.rec.log("bench/carriage/tip/liquid", rr.Cylinders3D(
            centers=[[0, 0, h / 2]], lengths=[max(h, 0.05)], radii=[2.6], colors=[color]))

    def relay_pulse(self, d: dict[str, Any], t_ns: int) -> None:
        """A timed relay pulse (too short for the pipette's state to show it), drawn where it happened."""
        ch = str(d["channel"])
        start = t_ns - int(self.clock.wall(float(d["actual_s"])) * 1e9)
        self.relays[ch] = True
        self._relays_row(start)
        self.relays[ch] = False
        self._relays_row(t_ns)

    def every(self, name: str, t_s: float, period_s: float) -> bool:
        """Whether stream `name` is due to be drawn again (its last drawing `period_s` old or more): a fast
        stream drawn at most 1/period_s times a second (the bus log keeps every sample)."""
        if t_s - self.last_drawn.get(name, -1e18) < period_s:
            return False
        self.last_drawn[name] = t_s
        return True

    def _spectrum(self, path: str, values: list[float]) -> None:
        self.rec.log(path, rr.BarChart(np.asarray(values, float), abscissa=np.asarray(self.wavelengths, float)
                                       if len(self.wavelengths) == len(values) else None))

    def _observation(self, d: dict[str, Any]) -> None:
        self.plot("plots/ceid/distance", d["value"])
        self.plot("plots/ceid/best", d["best"])
        self._spectrum("spectra/latest", d["spectrum"])
        looked = self.deck.sensor_vessel() if self.deck else None
        if looked is not None and len(self.wavelengths) == len(d["spectrum"]):
            self.measured[looked.ref] = spectrum_rgb(self.wavelengths, d["spectrum"])
            self._draw_liquids({looked.labware})
        self._event("ceid", None, "observation", f"trial {d['trial']}: {'/'.join(map(str, d['candidate']))} "
                    f"-> {d['value']:.4f} (best {d['best']:.4f})")

    def _event(self, service: str, op: str | None, kind: str, text: str, level: str = "INFO") -> None:
        self.gathered.text("events", self.t_ns, f"[{service}] {kind}{f' op={op}' if op else ''}: {text}", level)

    # ----------------------------------------------------------------- every sample
    def draw(self, key: str, t_ns: int, data: Any) -> bool:
        """Draw one decoded sample; False (and drawn as text) when its shape is not one the scene knows."""
        try:
            return self._draw_sample(key, t_ns, data)
        finally:
            if self.gathered.due(t_ns):
                self.gathered.send(t_ns)
            if self.last_keyframe is None:
                self.last_keyframe = t_ns
            elif t_ns - self.last_keyframe >= KEYFRAME_S * 1e9:
                self.keyframe(t_ns)

    def keyframe(self, t_ns: int) -> None:
        """What changes seldom, drawn again as it is (at t_ns): the levels, the racks, the tip, the commanded
        point and the trail."""
        self.last_keyframe = t_ns
        if self.deck is not None:
            self._draw_liquids(set(self.deck.wells))
            for lw in self.deck.of_kind("tiprack"):
                self._draw_tips(lw, self.used, again=True)
        if self.tip is not None:
            self._draw_tip()
        if self.target is not None:
            self._draw_target()
        if self.drawn_to is not None:
            self._draw_trail()

    def flush(self) -> None:
        """Send what is gathered now, and the path as it is (the twin between samples, and before it closes)."""
        self._draw_path()
        self.gathered.send(self.t_ns)

    def _draw_sample(self, key: str, t_ns: int, data: Any) -> bool:
        self.t_ns = t_ns
        self.rec.set_time(TIMELINE, timestamp=np.datetime64(t_ns, "ns"))
        parts = key.split("/")[2:]
        if len(parts) < 2 or not isinstance(data, dict):
            return self._unknown(key, data)
        service, kind = parts[0], "/".join(parts[1:])
        named = data.get("service")
        if isinstance(named, str) and named != service:  # the key is the sender (shared/identity.py)
            FORGERIES.note(key, named, kind)
            return True
        try:
            self._draw(service, kind, data, t_ns / 1e9)
            return True
        except (KeyError, TypeError, ValueError, IndexError, AttributeError, RainbotError):
            return self._unknown(key, data)

    def _draw(self, service: str, kind: str, d: dict[str, Any], t_s: float) -> None:
        """A service's own samples by the drawer its package declares (shared/registry.py: `twin`); every
        service's events as text; the campaign's by the scene itself."""
        if service == "lease":  # a run's lease, renewed twice a second: an event when it is taken or let go
            held = bool(d["held"])
            if self.leases.get(kind) != held:
                self.leases[kind] = held
                self._event(kind, None, "lease", f"{'held' if held else 'released'} "
                                                 f"(run {d.get('run_id') or '-'})")
            return
        if service not in self.drawers:
            self.drawers[service] = twin_drawer(service)
        drawer = self.drawers[service]
        drawn = drawer is not None and drawer(self, kind, d, t_s)
        if kind == "event":
            level = {"estop": "ERROR", "fault": "WARN", "not_a_query": "WARN"}.get(d["kind"], "INFO")
            self._event(service, d.get("op"), d["kind"], json.dumps(d.get("data", {}), default=str)[:300],
                        level)
        elif drawn:
            return
        elif kind == "state":
            pass
        elif service == "ceid" and kind == "observation":
            self._observation(d)
        elif service == "ceid" and kind == "target":
            self.wavelengths = [float(w) for w in d["wavelengths"]]
            self._spectrum("spectra/target", d["spectrum"])
        elif service == "ceid" and kind == "proposal":
            self._event("ceid", None, f"proposal ({d['status']})", f"from trial {d['trial']}: "
                        + "  ".join("/".join(map(str, c)) for c in d["batch"]))
        else:
            raise KeyError(kind)

    def _unknown(self, key: str, data: Any) -> bool:
        self.unknown += 1
        self.gathered.text("events/unknown", self.t_ns, f"{key}: {json.dumps(data, default=str)[:300]}", "WARN")
        return False
