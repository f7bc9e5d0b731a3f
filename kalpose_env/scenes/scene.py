"""One sequence's scene: its street, where vehicles enter, which vehicles, the ego's plan, parked cars.

:class:`Scene` sets up one sequence before the traffic simulation runs and answers the
simulation's per-vehicle requests with draws from the scene's own generator:

*Street.* The road (:func:`~kalpose_env.scenes.road.build_road`), its lanes (keys unique to the
scene) and, at straight signalised intersections, the cross streets: a straight path and two
turn-on paths (onto the road in each direction) per side, each with a stop line.

*Entries.* Cars are spawned at the edges of a bubble around the ego (260 m ahead, 120 m behind)
and at the start of cross streets whenever a lane has room (a headway of 8 m plus an exponential
gap whose mean is the layout's, divided by ``traffic_density``), so cars keep entering and leaving.

*Vehicles* (kinds :data:`~kalpose_env.scenes.config.KIND_NAMES`): same-direction traffic in the ego
lane and next to it, oncoming traffic, crossing traffic, turning cars (off the road into the cross
street at the next straight signalised intersection, or from the cross street onto the road), cars
pulling up for a few seconds, and parked cars on both sides (:func:`parked_cars`; the left side
facing the other way). Car sizes are drawn around ``h, w, l = 1.53, 1.63, 3.88`` m; vans and
trucks (``other_vehicle_share``) move and occlude like cars but are not cars, so they make no
tracks (as in KITTI's ``Car`` class). A turn is a path built when the car reaches its stop line
(:meth:`Scene.switch`); a car that turned on rejoins the road with a short lateral blend.

*Ego.* The ego is one of the IDM cars (in its own lane, behind its leader, stopping at red lights)
with a desired speed that changes every 8–25 s within 0–``ego_max_speed`` m/s, occasional stops
and (on multi-lane roads) lane changes. Its camera yaws by a few mrad of lane-keeping wobble
(three sinusoids of 2–12 s).
"""

from __future__ import annotations

import numpy as np
import numpy.typing as npt

from kalpose_env.geometry import DT
from kalpose_env.scenes.config import (
    KIND_CROSSING,
    KIND_ONCOMING,
    KIND_SAME,
    KIND_TURNING,
    Layout,
    SceneConfig,
)
from kalpose_env.scenes.road import (
    CROSS_HALF,
    CROSS_REACH,
    PATH_DS,
    STOP_BACK,
    build_road,
    integrate_path,
)
from kalpose_env.scenes.state import INF, Banks, Entry

FloatArray = npt.NDArray[np.float64]


class Scene:
    """One sequence: its road, entries, ego plan and random generator (simulated by a ``World``)."""

    def __init__(
        self,
        banks: Banks,
        idx: int,
        rng: np.random.Generator,
        layout: Layout,
        n_frames: int,
        cfg: SceneConfig,
    ):
        self.banks = banks
        self.idx = idx
        self.sequence = idx
        self.rng = rng
        self.lay = layout
        self.cfg = cfg
        self.n_frames = n_frames
        self.n_total = n_frames + cfg.warmup_frames
        self.s_start = 250.0
        length = self.s_start + cfg.ego_max_speed * 1.05 * self.n_total * DT + 450.0
        self.road = build_road(rng, layout, length, self.s_start, cfg)
        self.paths = banks.paths
        self.cars = banks.cars
        self.lane_base = idx * 10000
        self.fam_fwd, self.fam_rev = 2 * idx, 2 * idx + 1
        self.inter_base = banks.add_intersections(self.road)
        same = sorted(layout.same_lanes)
        onc = sorted(layout.oncoming_lanes)
        self.same = same
        self.onc = onc
        self.d_axis = 0.5 * (same[-1] + onc[0])
        every = list(layout.same_lanes + layout.oncoming_lanes + layout.parking)
        self.half_width = 0.5 * (max(every) - min(every)) + 1.5
        self.lane_d: dict[int, float] = {}
        self.lane_dir: dict[int, float] = {}
        for j, d in enumerate(same):
            self.lane_d[self.lane_base + j] = d
            self.lane_dir[self.lane_base + j] = 1.0
        for j, d in enumerate(onc):
            self.lane_d[self.lane_base + 10 + j] = d
            self.lane_dir[self.lane_base + 10 + j] = -1.0
        self.next_lane_key = self.lane_base + 100
        self.entries: list[Entry] = []
        #: turn-on path id → (σ at the end of the arc, road s there, direction, target lane d)
        self.turn_on: dict[int, tuple[float, float, float, float]] = {}
        n_w = 3
        lam = rng.uniform(300.0, 900.0, n_w)
        ang = rng.uniform(0.0, 2 * np.pi, n_w)
        #: ground elevation waves: rows [amplitude, kx, ky, phase]
        self.waves = np.stack(
            [
                rng.uniform(0.1, 0.4, n_w),
                2 * np.pi / lam * np.cos(ang),
                2 * np.pi / lam * np.sin(ang),
                rng.uniform(0.0, 2 * np.pi, n_w),
            ],
            axis=1,
        )
        self._setup_stop_lines_and_cross()
        self._setup_entries()
        self._setup_ego()
        for e in self.entries:
            e.seq = idx
        banks.entries.extend(self.entries)

    # -- set-up ------------------------------------------------------------------------
    def _add_stops(self, fam: int, q: float, inter: int, cross: bool) -> None:
        self.banks.add_stop(fam, q, self.inter_base + inter, cross)

    def _setup_stop_lines_and_cross(self) -> None:
        road = self.road
        for k, (sk, turn, sig) in enumerate(zip(road.inter_s, road.inter_turn, road.signal, strict=True)):
            if sig:
                self._add_stops(self.fam_fwd, sk - STOP_BACK, k, False)
                self._add_stops(self.fam_rev, -(sk + STOP_BACK), k, False)
            if turn or not sig or self.lay.cross_gap <= 0:
                continue
            for c in (1, -1):
                s_c = sk + c * CROSS_HALF
                cx, cy, cpsi, _ = road.at(np.array([s_c]))
                nx, ny = -np.sin(cpsi[0]), np.cos(cpsi[0])
                d_start = self.d_axis - c * CROSS_REACH
                n_pts = int(2 * CROSS_REACH / PATH_DS) + 1
                dd = d_start + c * np.arange(n_pts) * PATH_DS
                px, py = cx[0] + dd * nx, cy[0] + dd * ny
                heading = cpsi[0] + c * np.pi / 2
                straight = self.paths.add(px, py, np.full(n_pts, heading), np.zeros(n_pts - 1))
                lane = self._new_lane()
                sig_stop = CROSS_REACH - self.half_width - 3.0
                self._add_stops(self.banks.fam_path0 + straight, sig_stop, k, True)
                turns: list[int] = []
                for dirn in (1.0, -1.0):
                    if dirn > 0:
                        d_t = self.same[0] if c > 0 else self.same[-1]
                    else:
                        d_t = self.onc[0] if c > 0 else self.onc[-1]
                    radius = self.rng.uniform(5.5, 7.5) if c * dirn > 0 else self.rng.uniform(8.0, 10.0)
                    n_arc = round(0.5 * np.pi * radius / PATH_DS)
                    radius = n_arc * PATH_DS / (0.5 * np.pi)
                    n_a = round(c * (d_t - c * radius - d_start) / PATH_DS)
                    tau = -c * dirn
                    kap = np.concatenate([np.full(n_arc, tau / radius), np.zeros(12)])
                    ax, ay, apsi = integrate_path(float(px[n_a]), float(py[n_a]), heading, kap, PATH_DS)
                    x_all = np.concatenate([px[:n_a], ax])
                    y_all = np.concatenate([py[:n_a], ay])
                    psi_all = np.concatenate([np.full(n_a, heading), apsi])
                    k_all = np.concatenate([np.zeros(n_a), kap])
                    p = self.paths.add(x_all, y_all, psi_all, k_all)
                    self._add_stops(self.banks.fam_path0 + p, sig_stop, k, True)
                    self.turn_on[p] = (n_a + n_arc) * PATH_DS, s_c + dirn * radius, dirn, d_t
                    turns.append(p)
                self.entries.append(
                    Entry(lane, 1, KIND_CROSSING, 0.0, 0.0, (straight, *turns), k, self.headway(True))
                )

    def _new_lane(self) -> int:
        self.next_lane_key += 1
        return self.next_lane_key

    def headway(self, cross: bool = False) -> float:
        """Room (m) a lane must have before its entry spawns the next car: 8 m + an exponential gap."""
        mean = (self.lay.cross_gap if cross else self.lay.gap) / max(self.cfg.traffic_density, 1e-3)
        return 8.0 + float(self.rng.exponential(mean))

    def _setup_entries(self) -> None:
        for key, d in self.lane_d.items():
            dirn = self.lane_dir[key]
            kind = KIND_SAME if dirn > 0 else KIND_ONCOMING
            if dirn > 0:
                self.entries.append(Entry(key, 1, kind, dirn, d, road_edge="rear", next_gap=self.headway()))
                self.entries.append(Entry(key, -1, kind, dirn, d, road_edge="front", next_gap=self.headway()))
            else:
                self.entries.append(Entry(key, 1, kind, dirn, d, road_edge="front", next_gap=self.headway()))

    def _setup_ego(self) -> None:
        rng, cfg = self.rng, self.cfg
        ego_lane = int(np.flatnonzero(np.asarray(self.same) == 0.0)[0])
        v_start = 0.0 if rng.random() < 0.2 else rng.uniform(4.0, cfg.ego_max_speed)
        self.ego = self.cars.add(
            kind=-1, h=1.5, w=1.7, l=4.5, v0=v_start, th=1.2, s0=2.5, amax=1.5, b=2.0,
            s=self.s_start, dirn=1.0, d=0.0, d_from=0.0, d_to=0.0, v=v_start,
            lane=self.lane_base + ego_lane, fam=self.fam_fwd, is_other=1, seq=self.idx,
        )  # fmt: skip
        # desired-speed schedule and pull-up stops of the ego
        n = self.n_total
        v0 = np.empty(n)
        self.ego_stop_at: dict[int, float] = {}
        t = 0
        first = True
        while t < n:
            dur = int(rng.uniform(8.0, 25.0) / DT)
            if first and v_start == 0.0:
                self.ego_stop_at[0] = rng.uniform(3.0, 25.0)
            elif rng.random() < 0.1:
                self.ego_stop_at[t] = rng.uniform(3.0, 12.0)
            if rng.random() < 0.15:
                v0[t : t + dur] = rng.uniform(2.0, 6.0)
            else:
                v0[t : t + dur] = rng.uniform(7.0, cfg.ego_max_speed)
            first = False
            t += dur
        self.ego_v0 = v0
        self.wobble = np.zeros(n)
        tt = np.arange(n) * DT
        for _ in range(3):
            self.wobble += rng.uniform(0.0, 0.003) * np.sin(
                2 * np.pi * tt / rng.uniform(2.0, 12.0) + rng.uniform(0, 6.3)
            )

    # -- vehicles ------------------------------------------------------------------------
    def _new_vehicle_attrs(self, kind: int) -> dict[str, float]:
        rng = self.rng
        other = rng.random() < self.cfg.other_vehicle_share
        if other:
            h, w, length = rng.uniform(2.0, 3.4), rng.uniform(1.9, 2.5), rng.uniform(5.0, 10.0)
        else:
            h = float(np.clip(rng.normal(1.53, 0.14), 1.25, 2.0))
            w = float(np.clip(rng.normal(1.63, 0.10), 1.4, 1.95))
            length = float(np.clip(rng.normal(3.88, 0.43), 3.0, 5.2))
        return {
            "kind": kind,
            "is_other": int(other),
            "h": h,
            "w": w,
            "l": length,
            "th": rng.uniform(1.0, 1.8),
            "s0": rng.uniform(2.0, 3.0),
            "amax": rng.uniform(1.0, 2.0),
            "b": rng.uniform(1.5, 2.5),
            "range": self.draw_range(1)[0],
        }

    def draw_range(self, n: int) -> FloatArray:
        """Labelling ranges ``r = min + (max - min) u²`` of ``n`` cars (see :class:`SceneConfig`)."""
        lo, hi = self.cfg.min_range, self.cfg.max_range
        return lo + (hi - lo) * self.rng.random(n) ** 2

    def draw_v0(self) -> float:
        """Desired speed of a new road car: normal about the layout's speed (σ 15 %), at least 3 m/s."""
        return max(3.0, float(self.rng.normal(self.lay.speed, 0.15 * self.lay.speed)))

    def spawn_road(self, e: Entry, s: float, v0: float, v_lead: float) -> None:
        """A new car at road position ``s`` of entry ``e`` (no faster than its leader); some plan a
        pull-up stop or a turn off the road."""
        rng = self.rng
        attrs = self._new_vehicle_attrs(e.kind)
        v = min(v0, v_lead) if np.isfinite(v_lead) else v0
        j = self.cars.add(
            **attrs, v0=v0, v=v, s=s, dirn=e.dirn, d=e.d, d_from=e.d, d_to=e.d, lane=e.lane,
            fam=self.fam_fwd if e.dirn > 0 else self.fam_rev, seq=self.idx,
        )  # fmt: skip
        cars = self.cars
        # a few cars pull up for a while (parking manoeuvre, drop-off)
        if rng.random() < 0.05:
            cars.f["stop_q"][j] = e.dirn * s + rng.uniform(40.0, 200.0)
            cars.f["stop_dur"][j] = rng.uniform(3.0, 12.0)
        # turn off the road at the next straight signalised intersection with cross traffic
        if rng.random() < 0.3 and len(self.road.inter_s):
            ks = self.road.inter_s
            ahead = np.flatnonzero((ks - s) * e.dirn > STOP_BACK + 5.0)
            if len(ahead):
                k = int(ahead[0] if e.dirn > 0 else ahead[-1])
                has_cross = self.road.signal[k] and not self.road.inter_turn[k] and self.lay.cross_gap > 0
                lanes = self.same if e.dirn > 0 else self.onc
                outer, inner = (lanes[0], lanes[-1]) if e.dirn > 0 else (lanes[-1], lanes[0])
                options = []
                if e.d == outer:
                    options.append(-e.dirn)  # right turn
                if e.d == inner:
                    options.append(e.dirn)  # left turn
                if has_cross and options:
                    c = float(rng.choice(options))
                    cars.i["turn_k"][j] = k
                    cars.i["turn_c"][j] = int(c)
                    cars.i["kind"][j] = KIND_TURNING
                    q_sw = e.dirn * (ks[k] - e.dirn * STOP_BACK)
                    cars.f["switch_q"][j] = q_sw
                    cars.f["cap_q"][j] = q_sw + 6.0
                    cars.f["cap_v"][j] = rng.uniform(3.5, 5.0)

    def spawn_cross(self, e: Entry, v_lead: float) -> None:
        """A new car at the start of a cross street: straight on, or (30 %) turning onto the road."""
        rng = self.rng
        turn = rng.random() < 0.3
        p = e.paths[1 + int(rng.integers(2))] if turn else e.paths[0]
        attrs = self._new_vehicle_attrs(KIND_TURNING if turn else KIND_CROSSING)
        v0 = max(4.0, rng.normal(11.0, 1.5))
        v = min(v0, v_lead) if np.isfinite(v_lead) else v0
        fam = self.banks.fam_path0 + p
        j = self.cars.add(**attrs, v0=v0, v=v, mode=1, path=p, sig=0.0, lane=e.lane, fam=fam, seq=self.idx)
        if p in self.turn_on:
            self.cars.f["switch_q"][j] = self.turn_on[p][0]

    def switch(self, j: int) -> None:
        """Road → turn path (at the stop line) or turn path → road (at the end of the arc)."""
        cars, road, rng = self.cars, self.road, self.rng
        f, i = cars.f, cars.i
        if i["mode"][j] == 0:
            k, c, dirn = int(i["turn_k"][j]), float(i["turn_c"][j]), float(f["dirn"][j])
            s_sw = f["switch_q"][j] * dirn
            over = f["s"][j] * dirn - f["switch_q"][j]
            sk = road.inter_s[k]
            s_c = sk + c * CROSS_HALF
            radius = rng.uniform(5.5, 7.5) if c * dirn < 0 else rng.uniform(8.0, 10.0)
            lead = max(dirn * (s_c - dirn * radius - s_sw), 0.0)
            d0 = f["d"][j]
            x0, y0, psi0, _ = road.at(np.array([s_sw]))
            px = x0[0] - d0 * np.sin(psi0[0])
            py = y0[0] + d0 * np.cos(psi0[0])
            heading = psi0[0] + (0.0 if dirn > 0 else np.pi)
            n_l, n_arc, n_out = round(lead / PATH_DS), round(0.5 * np.pi * radius / PATH_DS), 480
            tau = c * dirn
            kap = np.concatenate(
                [np.zeros(n_l), np.full(n_arc, tau * 0.5 * np.pi / (n_arc * PATH_DS)), np.zeros(n_out)]
            )
            xs, ys, psis = integrate_path(px, py, heading, kap, PATH_DS)
            p = self.paths.add(xs, ys, psis, kap)
            i["mode"][j] = 1
            i["path"][j] = p
            f["sig"][j] = over
            i["lane"][j] = self._new_lane()
            i["fam"][j] = self.banks.fam_path0 + p
            f["switch_q"][j] = INF
        else:
            p = int(i["path"][j])
            _, s_end, dirn, d_t = self.turn_on[p]
            # project the car's position onto the (straight) road near the intersection and
            # blend the few-cm grid mismatch away with a short lateral move
            px, py, _, _ = self.paths.at(np.array([p]), np.array([f["sig"][j]]))
            cx, cy, cpsi, _ = road.at(np.array([s_end]))
            ddx, ddy = px[0] - cx[0], py[0] - cy[0]
            along = np.cos(cpsi[0]) * ddx + np.sin(cpsi[0]) * ddy
            lat = -np.sin(cpsi[0]) * ddx + np.cos(cpsi[0]) * ddy
            i["mode"][j] = 0
            f["s"][j] = s_end + along
            f["dirn"][j] = dirn
            f["d"][j] = f["d_from"][j] = lat
            f["d_to"][j] = d_t
            i["in_lc"][j] = 1
            f["lc_p"][j] = 0.0
            f["lc_len"][j] = 15.0
            lanes = self.same if dirn > 0 else self.onc
            i["lane"][j] = self.lane_base + lanes.index(d_t) + (0 if dirn > 0 else 10)
            i["fam"][j] = self.fam_fwd if dirn > 0 else self.fam_rev
            i["path"][j] = -1
            f["switch_q"][j] = INF

    def initial_traffic(self) -> None:
        """Fill the bubble with cars at headway spacing before the warm-up starts."""
        s_e = self.s_start
        for e in self.entries:
            if not e.road_edge or (e.road_edge == "rear" and e.dirn > 0):
                continue
            pos = s_e - 110.0 + self.headway() * self.rng.random()
            while pos < s_e + 250.0:
                if not (e.d == 0.0 and e.dirn > 0 and abs(pos - s_e) < 12.0):
                    self.spawn_road(e, pos, self.draw_v0(), INF)
                pos += self.headway() + 5.0


def parked_cars(scene: Scene) -> dict[str, FloatArray]:
    """Static cars along the kerbs: world pose and box, sorted by road s."""
    rng, road, lay = scene.rng, scene.road, scene.lay
    occ = np.clip(lay.parked_occupancy * scene.cfg.parked_density, 0.0, 1.0)
    out: dict[str, list[FloatArray]] = {
        k: [] for k in ("s", "x", "y", "psi", "h", "w", "l", "other", "range")
    }
    for side_d in lay.parking:
        n = int(road.length / 5.0) + 10
        length = np.clip(rng.normal(3.88, 0.43, n), 3.0, 5.2)
        other = rng.random(n) < scene.cfg.other_vehicle_share
        length = np.where(other, rng.uniform(5.0, 7.5, n), length)
        gaps = length + 0.6 + rng.exponential(1.5, n)
        s = 2.0 + np.cumsum(gaps)
        keep = s < road.length - 2.0
        block = (s // 40.0).astype(np.int64)
        block_occ = rng.random(block.max() + 1 if len(block) else 1) < occ
        keep &= block_occ[block]
        if len(road.inter_s):
            keep &= np.min(np.abs(s[:, None] - road.inter_s[None, :]), axis=1) > 22.0
        m = int(keep.sum())
        s, length, other = s[keep], length[keep], other[keep]
        rx, ry, rpsi, _ = road.at(s)
        d = side_d + rng.normal(0.0, 0.12, m)
        h = np.where(other, rng.uniform(1.9, 2.8, m), np.clip(rng.normal(1.53, 0.14, m), 1.25, 2.0))
        w = np.where(other, rng.uniform(1.9, 2.3, m), np.clip(rng.normal(1.63, 0.10, m), 1.4, 1.95))
        facing = 0.0 if side_d < scene.d_axis else np.pi
        out["s"].append(s)
        out["x"].append(rx - d * np.sin(rpsi))
        out["y"].append(ry + d * np.cos(rpsi))
        out["psi"].append(rpsi + facing + rng.normal(0.0, 0.04, m))
        out["h"].append(h)
        out["w"].append(w)
        out["l"].append(length)
        out["other"].append(other.astype(np.float64))
        out["range"].append(scene.draw_range(m))
    res = {k: np.concatenate(v) if v else np.zeros(0) for k, v in out.items()}
    order = np.argsort(res["s"], kind="stable")
    return {k: v[order] for k, v in res.items()}
