"""The traffic simulation: every vehicle of every scene advanced in lock-step, frame by frame.

:class:`World` holds the shared banks (:class:`~kalpose_env.scenes.state.Banks`) of all scenes of
one call and advances them together: one numpy operation per frame moves every car of every scene,
so the cost per frame is paid once, not once per scene (the 21 scenes take about 2.5 s on one slow
core). Scenes never interact (lanes, stop lines and paths carry scene-unique keys) and each draws
only from its own generator, so a scene's result does not depend on which others run with it.

*Motion.* Vehicles are kinematic bicycles that track the curvature of their path exactly: with
wheelbase ``L`` and steering ``δ = atan(L κ(σ))`` the bicycle equations ::

    Ẋ = v cos ψ,    Ẏ = v sin ψ,    ψ̇ = v tan(δ) / L = v κ(σ),    σ̇ = v

reduce to motion along the path by arc length ``σ``; speed and yaw rate both change (the yaw rate
follows the path curvature and the speed). The speed follows the Intelligent Driver Model (IDM)::

    v̇ = a [1 - (v / v₀)⁴ - (s*(v, Δv) / g)²],     s* = s₀ + max(0, v T + v Δv / (2 √(a b)))

with gap ``g`` to the leader in the same lane (or to a red light's stop line, or to a point where
the car pulls up for a few seconds), desired speed ``v₀`` capped by curves (lateral acceleration
≤ 2.5 m/s²) and by turns ahead; ``v̇`` is clipped to [-9, a] m/s² and ``v ≥ 0``. Lane changes
shift ``d`` smoothly over 30–60 m of travel, ``d(p) = d₀ + Δd (1 - cos πp) / 2``; the heading then
turns by ``atan(∂d/∂σ)`` so the box always points where the car goes.

*Lights.* A signalised intersection of cycle ``C``, green share ``g`` and offset ``o`` is green for
the road while ``(t + o) mod C < g C``; the cross street gets green while the road is red, less
2 s all-red at each end.

*Per frame* (:meth:`World.run`): step every vehicle, spawn where a lane has room (every 3rd
frame), start lane changes (every 10th), despawn cars that leave the bubble around their own ego
(140 m behind, 290 m ahead) or reach the end of their path (or get 350 m away from it).
``warmup_frames`` run before frame 0; from frame 0 on, every moving vehicle's world pose is
recorded (:class:`~kalpose_env.scenes.state.Record`).
"""

from __future__ import annotations

import numpy as np
import numpy.typing as npt

from kalpose_env.geometry import DT
from kalpose_env.scenes.road import PATH_DS, ROAD_DS
from kalpose_env.scenes.scene import Scene
from kalpose_env.scenes.state import FAM_BIG, FLOAT_ROW, INF, INT_ROW, Banks, Record

FloatArray = npt.NDArray[np.float64]
IntArray = npt.NDArray[np.int64]
BoolArray = npt.NDArray[np.bool_]


class World(Banks):
    """All scenes of one call, simulated in lock-step (see the module docstring)."""

    def __init__(self, n_scenes: int) -> None:
        super().__init__(n_scenes)
        self.scenes: list[Scene] = []
        self.rec = Record([], [], [], [], [], [], [])

    def finalize(self) -> None:
        """Freeze the banks once every scene is set up (roads, intersections, stop lines)."""
        roads = self._roads
        self.r_start = np.cumsum([0] + [len(r.x) for r in roads])[:-1].astype(np.int64)
        self.r_n = np.array([len(r.x) for r in roads], dtype=np.int64)
        self.rx = np.concatenate([r.x for r in roads])
        self.ry = np.concatenate([r.y for r in roads])
        self.rpsi = np.concatenate([r.psi for r in roads])
        self.rvf = np.concatenate([r.vlim_fwd for r in roads])
        self.rvr = np.concatenate([r.vlim_rev for r in roads])
        inter = np.concatenate(self._inter) if self._inter else np.zeros((0, 4))
        self.i_cycle, self.i_green = inter[:, 0], inter[:, 1] * inter[:, 0]
        self.i_off, self.i_signal = inter[:, 2], inter[:, 3] > 0
        st = sorted(self._stops, key=lambda r: r[0] * FAM_BIG + r[1])
        self.stop_fam = np.array([r[0] for r in st], dtype=np.int64)
        self.stop_q = np.array([r[1] for r in st])
        self.stop_inter = np.array([r[2] for r in st], dtype=np.int64)
        self.stop_cross = np.array([r[3] for r in st], dtype=bool)
        self.stop_key = self.stop_fam * FAM_BIG + self.stop_q
        sc = self.scenes
        n_t = max(s.n_total for s in sc)
        self.n_total = np.array([s.n_total for s in sc])
        self.ego_slot = np.array([s.ego for s in sc], dtype=np.int64)
        self.ego_v0 = np.zeros((len(sc), n_t))
        for s in sc:
            self.ego_v0[s.idx, : s.n_total] = s.ego_v0
        self.ego_acc = np.zeros((len(sc), n_t))
        self.ego_pose = np.zeros((len(sc), n_t, 4))  # X, Y, psi, v
        self.ego_s = np.zeros((len(sc), n_t))
        en = self.entries
        self.e_seq = np.array([e.seq for e in en], dtype=np.int64)
        self.e_edge = np.array([{"": 0, "rear": 1, "front": 2}[e.road_edge] for e in en])
        self.e_dirn = np.array([e.dirn for e in en])
        self.e_lane = np.array([e.lane for e in en], dtype=np.int64)
        self.e_side = np.array([e.side for e in en])
        self.e_inter_s = np.array([sc[e.seq].road.inter_s[e.inter] if e.inter >= 0 else 0.0 for e in en])
        self.e_rlen = np.array([sc[e.seq].road.length for e in en])
        self._cur: tuple[IntArray, FloatArray, IntArray, FloatArray] = (
            np.zeros(0, dtype=np.int64),
            np.zeros(0),
            np.zeros(0, dtype=np.int64),
            np.zeros(0),
        )

    def road_at(self, s: FloatArray, seq: IntArray) -> tuple[FloatArray, FloatArray, FloatArray]:
        """Centre line x, y, heading of each car's own road at arc length ``s``."""
        fi = np.minimum(np.maximum(s * (1.0 / ROAD_DS), 0.0), self.r_n[seq] - 1.000001)
        i0 = fi.astype(np.int64)
        a = fi - i0
        i = self.r_start[seq] + i0
        x = self.rx[i] + a * (self.rx[i + 1] - self.rx[i])
        y = self.ry[i] + a * (self.ry[i + 1] - self.ry[i])
        return x, y, self.rpsi[i] + a * (self.rpsi[i + 1] - self.rpsi[i])

    def _red(self, js: IntArray, tsec: float) -> BoolArray:
        """Whether stop lines ``js`` show red at ``tsec`` (road and cross phases, 2 s all-red)."""
        k = self.stop_inter[js]
        cyc = self.i_cycle[k]
        ph = np.mod(tsec + self.i_off[k], cyc)
        g = self.i_green[k]
        sig = self.i_signal[k]
        road_red = sig & (ph >= g)
        cross_red = ~(sig & (ph >= g + 2.0) & (ph < cyc - 2.0))
        return np.where(self.stop_cross[js], cross_red, road_red)

    # -- one time step ---------------------------------------------------------------------
    def step(self, t: int) -> None:
        """Advance every active vehicle of every scene by one frame (IDM, lane changes, turns)."""
        cars, F, I, fi, ii = self.cars, self.cars.F, self.cars.I, FLOAT_ROW, INT_ROW
        tsec = t * DT
        live = np.flatnonzero(t < self.n_total)
        for sc in self.scenes:
            if t == sc.n_total:  # scene over: retire its vehicles
                I[ii["active"], : cars.n] *= cars.I[ii["seq"], : cars.n] != sc.idx
            elif t < sc.n_total and t in sc.ego_stop_at:
                e = sc.ego
                v_e = F[fi["v"], e]
                F[fi["stop_q"], e] = F[fi["s"], e] + max(v_e * v_e / 3.0, 3.0) + 3.0
                F[fi["stop_dur"], e] = sc.ego_stop_at[t]
                F[fi["stop_rel"], e] = INF
        egos = self.ego_slot[live]
        F[fi["v0"], egos] = self.ego_v0[live, t]
        ids = np.flatnonzero(I[ii["active"], : cars.n])
        ego_pos = np.searchsorted(ids, egos)
        G, H = F[:, ids], I[:, ids]
        seq = H[ii["seq"]]
        ego_of = np.zeros(len(self.scenes), dtype=np.int64)
        ego_of[live] = ego_pos
        ego_of = ego_of[seq]  # position (in ids) of each car's own ego
        road_m = H[ii["mode"]] == 0
        s, dirn, sig, v, length = G[fi["s"]], G[fi["dirn"]], G[fi["sig"]], G[fi["v"]], G[fi["l"]]
        q = np.where(road_m, dirn * s, sig)
        lane = H[ii["lane"]]
        half = 0.5 * length
        # leader in the same lane: the next car along q
        order = np.lexsort((q, lane))
        gap = np.full(len(ids), INF)
        dv = np.zeros(len(ids))
        lo, hi = order[:-1], order[1:]
        same = lane[lo] == lane[hi]
        lo, hi = lo[same], hi[same]
        gap[lo] = q[hi] - q[lo] - half[lo] - half[hi]
        dv[lo] = v[lo] - v[hi]
        # red lights: the next stop line of the car's family is a standing obstacle
        fam = H[ii["fam"]]
        n_stop = len(self.stop_key)
        if n_stop:
            front = q + half - 0.5
            js = np.minimum(np.searchsorted(self.stop_key, fam * FAM_BIG + front), n_stop - 1)
            has = (self.stop_fam[js] == fam) & (self.stop_q[js] >= front)
            if has.any():
                dist = self.stop_q[js] - q - half
                stoppable = v * v < 10.0 * np.maximum(dist, 0.0) + 1.0
                use = has & stoppable & (dist < gap) & self._red(js, tsec)
                gap = np.where(use, dist, gap)
                dv = np.where(use, v, dv)
        # pull-up stops: an obstacle at stop_q until stop_dur seconds after arriving there
        sq, rel = G[fi["stop_q"]], G[fi["stop_rel"]]
        pending = sq < INF
        if pending.any():
            dist = sq - q - half
            arrived = pending & (rel == INF) & (dist < 4.0) & (v < 0.3)
            rel = np.where(arrived, tsec + G[fi["stop_dur"]], rel)
            done = rel <= tsec
            sq = np.where(done, INF, sq)
            rel = np.where(done, INF, rel)
            G[fi["stop_q"]], G[fi["stop_rel"]] = sq, rel
            use = (sq < INF) & (dist < gap)
            gap = np.where(use, np.maximum(dist, 0.0), gap)
            dv = np.where(use, v, dv)
        # desired speed: own, curve limit of the path, approach to a turn
        si = np.minimum(np.maximum(s * (1.0 / ROAD_DS), 0.0), self.r_n[seq] - 1).astype(np.int64)
        si += self.r_start[seq]
        vlim = np.where(dirn > 0, self.rvf[si], self.rvr[si])
        any_path = not road_m.all()
        if any_path:
            p = np.maximum(H[ii["path"]], 0)
            vlim = np.where(road_m, vlim, self.paths.at(p, sig)[3])
        v0e = np.minimum(G[fi["v0"]], vlim)
        to_cap = G[fi["cap_q"]] - q
        capped = (to_cap > 0) & (to_cap < 200.0)
        if capped.any():
            vcap = np.sqrt(np.minimum(G[fi["cap_v"]], 50.0) ** 2 + 3.0 * np.maximum(to_cap, 0.0))
            v0e = np.where(capped, np.minimum(v0e, vcap), v0e)
        v0e = np.maximum(v0e, 0.5)
        # IDM
        amax, b = G[fi["amax"]], G[fi["b"]]
        s_star = G[fi["s0"]] + np.maximum(0.0, v * G[fi["th"]] + v * dv / (2.0 * np.sqrt(amax * b)))
        acc = amax * (1.0 - (v / v0e) ** 4 - (s_star / np.maximum(gap, 0.1)) ** 2)
        acc = np.minimum(np.maximum(acc, -9.0), amax)
        v_new = np.maximum(v + acc * DT, 0.0)
        dq = 0.5 * (v + v_new) * DT
        G[fi["v"]] = v_new
        self.ego_acc[live, t] = acc[ego_pos]
        # lane changes progress with distance travelled
        in_lc = H[ii["in_lc"]] == 1
        slope = np.zeros(len(ids))
        if in_lc.any():
            lc_len = np.where(in_lc, G[fi["lc_len"]], 1.0)
            lc_p = np.minimum(G[fi["lc_p"]] + dq / lc_len, 1.0)
            dd = G[fi["d_to"]] - G[fi["d_from"]]
            d_new = G[fi["d_from"]] + dd * 0.5 * (1.0 - np.cos(np.pi * lc_p))
            slope = np.where(in_lc, dd * 0.5 * np.pi * np.sin(np.pi * lc_p) / lc_len, 0.0)
            G[fi["lc_p"]] = np.where(in_lc, lc_p, G[fi["lc_p"]])
            G[fi["d"]] = np.where(in_lc, d_new, G[fi["d"]])
            H[ii["in_lc"]] = np.where(in_lc & (lc_p >= 1.0), 0, H[ii["in_lc"]])
        s_new = np.where(road_m, s + dirn * dq, s)
        sig_new = np.where(road_m, sig, sig + dq)
        G[fi["s"]], G[fi["sig"]] = s_new, sig_new
        F[:, ids], I[:, ids] = G, H
        # switches (turns off / onto the road)
        q_new = np.where(road_m, dirn * s_new, sig_new)
        sw = q_new >= G[fi["switch_q"]]
        if sw.any():
            for j in ids[sw]:
                self.scenes[int(I[ii["seq"], j])].switch(int(j))
            G, H = F[:, ids], I[:, ids]
            road_m = H[ii["mode"]] == 0
            s_new, sig_new, dirn = G[fi["s"]], G[fi["sig"]], G[fi["dirn"]]
            q_new = np.where(road_m, dirn * s_new, sig_new)
            any_path = not road_m.all()
        # world poses
        d = G[fi["d"]]
        rx, ry, rpsi = self.road_at(s_new, seq)
        x = rx - d * np.sin(rpsi)
        y = ry + d * np.cos(rpsi)
        psi = rpsi + np.where(dirn > 0, 0.0, np.pi) + dirn * np.arctan(slope)
        if any_path:
            p = np.maximum(H[ii["path"]], 0)
            px, py, ppsi, _ = self.paths.at(p, sig_new)
            x = np.where(road_m, x, px)
            y = np.where(road_m, y, py)
            psi = np.where(road_m, psi, ppsi)
        self.ego_pose[live, t] = np.stack([x[ego_pos], y[ego_pos], psi[ego_pos], v_new[ego_pos]], 1)
        self.ego_s[live, t] = s_new[ego_pos]
        warm = self.scenes[0].cfg.warmup_frames
        if t >= warm:
            self.rec.t.append(np.full(len(ids), t - warm, dtype=np.int64))
            self.rec.car.append(ids)
            self.rec.x.append(x)
            self.rec.y.append(y)
            self.rec.psi.append(psi)
            self.rec.v.append(v_new)
            self.rec.lc.append(in_lc.astype(np.float64))
        # despawn: out of the bubble around the own ego, or at the end of a path
        s_e = s_new[ego_of]
        out = road_m & ((s_new < s_e - 140.0) | (s_new > s_e + 290.0) | (s_new < 1.0))
        out |= road_m & (s_new > (self.r_n[seq] - 2) * ROAD_DS)
        if any_path:
            plen = (self.paths.count_arr[p] - 1) * PATH_DS
            far = (x - x[ego_of]) ** 2 + (y - y[ego_of]) ** 2 > 350.0**2
            out |= ~road_m & ((sig_new > plen - 0.5) | far)
        out[ego_pos] = False
        if out.any():
            I[ii["active"], ids[out]] = 0
            keep = ~out
            self._cur = (ids[keep], q_new[keep], H[ii["lane"]][keep], v_new[keep])
        else:
            self._cur = (ids, q_new, H[ii["lane"]], v_new)

    def spawn(self, t: int) -> None:
        """Spawn a vehicle at every entry whose lane has more room than its next headway."""
        ids, q, lane, v = self._cur
        live = t < self.n_total[self.e_seq]
        s_e = self.ego_s[self.e_seq, t]
        edge_s = np.where(self.e_edge == 1, s_e - 120.0, s_e + 260.0)
        road_ok = (edge_s > 5.0) & (edge_s < self.e_rlen - 5.0)
        cross_ok = np.abs(self.e_inter_s - s_e) <= 250.0
        live &= np.where(self.e_edge > 0, road_ok, cross_ok)
        q_entry = np.where(self.e_edge > 0, self.e_dirn * edge_s, 0.0)
        en = np.flatnonzero(live)
        if len(en) == 0 or len(ids) == 0:
            return
        keys = lane * FAM_BIG + q
        order = np.argsort(keys)
        keys, lanes_sorted, vs = keys[order], lane[order], v[order]
        e_lane = self.e_lane[en]
        e_key = e_lane * FAM_BIG + q_entry[en]
        pos = np.searchsorted(keys, e_key)
        nxt = np.minimum(pos, len(keys) - 1)
        prv = np.maximum(pos - 1, 0)
        has_next = (pos < len(keys)) & (lanes_sorted[nxt] == e_lane)
        has_prev = (pos > 0) & (lanes_sorted[prv] == e_lane)
        room = np.where(
            self.e_side[en] > 0,
            np.where(has_next, keys[nxt] - e_key, INF),
            np.where(has_prev, e_key - keys[prv], INF),
        )
        v_lead = np.where((self.e_side[en] > 0) & has_next, vs[nxt], INF)
        gaps = np.array([self.entries[n].next_gap for n in en])
        for m in np.flatnonzero(room >= gaps):
            e = self.entries[en[m]]
            sc = self.scenes[e.seq]
            if e.road_edge:
                v_e = float(self.ego_pose[e.seq, t, 3])
                v0 = sc.draw_v0()
                e.next_gap = sc.headway()
                if e.road_edge == "rear" and v0 < v_e + 1.0:
                    continue  # would only fall further behind
                if e.road_edge == "front" and e.dirn > 0 and v0 > v_e + 1.0 and sc.rng.random() < 0.7:
                    continue  # would drive away out of sight
                sc.spawn_road(e, float(q_entry[en[m]]) * e.dirn, v0, float(v_lead[m]))
            else:
                sc.spawn_cross(e, float(v_lead[m]))
                e.next_gap = sc.headway(True)

    def lane_changes(self) -> None:
        """Start lane changes (multi-lane roads) where the target lane has room."""
        ids, q, lane, v = self._cur
        f, i = self.cars.f, self.cars.i
        ok = (i["mode"][ids] == 0) & (i["in_lc"][ids] == 0) & (i["turn_c"][ids] == 0) & (v > 3.0)
        cand_all = ids[ok]
        seq_all = i["seq"][cand_all]
        for sc in self.scenes:
            if len(sc.same) < 2:
                continue
            cand = cand_all[seq_all == sc.idx]
            if len(cand) == 0:
                continue
            rng = sc.rng
            cand = cand[rng.random(len(cand)) < np.where(cand == sc.ego, 0.01, 0.04)]
            for j in cand:
                key = int(i["lane"][j])
                dirn = sc.lane_dir[key]
                lanes = sc.same if dirn > 0 else sc.onc
                tgt = lanes.index(sc.lane_d[key]) + int(rng.choice([-1, 1]))
                if tgt < 0 or tgt >= len(lanes):
                    continue
                new_key = sc.lane_base + tgt + (0 if dirn > 0 else 10)
                qj = dirn * f["s"][j]
                if np.any((lane == new_key) & (np.abs(q - qj) < max(15.0, 1.5 * f["v"][j]))):
                    continue
                i["lane"][j] = new_key
                i["in_lc"][j] = 1
                f["lc_p"][j] = 0.0
                f["lc_len"][j] = rng.uniform(30.0, 60.0)
                f["d_from"][j] = f["d"][j]
                f["d_to"][j] = lanes[tgt]

    def run(self) -> None:
        """Initial traffic, then every frame: step, spawn (every 3rd), lane changes (every 10th)."""
        for sc in self.scenes:
            sc.initial_traffic()
        for t in range(int(self.n_total.max())):
            self.step(t)
            if t % 3 == 0:
                self.spawn(t)
            if t % 10 == 5:
                self.lane_changes()
