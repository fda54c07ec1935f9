"""Rule-based IDM-MOBIL expert on the observation alone (paper Sec. III-B, eq. pi_R).

Pure math on the layout of :mod:`wmrmoe_ray.core.layout`, batched in torch over any leading shape,
so the planner can apply it to ``B x N`` decoded imagined observations and the evaluation harness to
a single real one. Nothing here reads simulator internals.

Longitudinal: IDM (Treiber 2000) toward ``v0`` behind the leader of the ego's lane (and, during a
lane change, also of the target lane; the smaller acceleration wins, as highway-env does).

Lateral: MOBIL (Kesting 2007) between the current lane and its neighbours:
a change to lane ``l'`` is *safe* if the new follower's predicted acceleration and the ego's own are
``>= -b_safe`` and no observed vehicle overlaps the ego's length in ``l'``; it is *worth it* if
``a_ego(l') - a_ego(l) + p * (followers' gains) >= gain_threshold``. The best safe, worthwhile lane
is the target; the steering follows highway-env's cascaded lateral/heading controller toward its
centre, clipped to the steering range. The target lane is always a lane of the road.
Lane keeping (target = current lane) may take its own gains (``recentre_kp_*``), and with
``commit_offset`` a car already well on its way toward a neighbouring lane that MOBIL finds safe
completes the change (the planner's shield inherits lane changes the plan began).

Partial observability: the observation holds only the K nearest vehicles. When every slot is
filled, a vehicle not observed in a lane may still be just beyond the K-th distance; with
``assume_unseen_follower`` the safety check then places a follower at that distance, moving at the
ego's speed plus ``unseen_follower_dv``, in every lane with no observed follower.

The other vehicles' IDM uses the expert's own ``T, a, b, delta`` with ``v0`` = their current speed
(no free-road acceleration), which errs toward braking.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace
from typing import Any

import torch

from wmrmoe_ray.core.layout import DEFAULT_LAYOUT, FEATURES_PER_VEHICLE, VEHICLE_LENGTH, Layout
from wmrmoe_ray.core.strict_config import check_range

_INF = 1e6


@dataclass(frozen=True)
class RuleExpertConfig:
    """IDM and MOBIL parameters of the ego's rule expert (highway-env defaults unless noted)."""

    v0: float = 30.0  # [m/s] desired speed (the road's speed limit)
    time_wanted: float = 1.5  # [s] T
    acc_max: float = 3.0  # [m/s^2] a
    comfort_dec: float = 5.0  # [m/s^2] b
    delta: float = 4.0  # IDM exponent
    distance_wanted: float = 10.0  # [m] s0, centre to centre (5 m jam gap + 5 m length)
    politeness: float = 0.0  # MOBIL p
    gain_threshold: float = 0.2  # [m/s^2] MOBIL a_th
    b_safe: float = 2.0  # [m/s^2] maximum braking imposed on the new follower
    overlap_margin: float = 2.0  # [m] extra bumper gap required beside the ego in the target lane
    lane_margin: float = 1.0  # [m] a vehicle belongs to a lane within width/2 + margin of its centre
    assume_unseen_follower: bool = True
    unseen_follower_dv: float = 2.0  # [m/s] unseen follower's speed over the ego's
    kp_lateral: float = 1.0 / 0.6  # [1/s] highway-env ControlledVehicle.KP_LATERAL
    kp_heading: float = 1.0 / 0.2  # [1/s] highway-env ControlledVehicle.KP_HEADING
    tau_pursuit: float = 0.1  # [s] highway-env TAU_PURSUIT (unused on straight roads)
    # lane keeping (target = current lane) with its own gains; 0 = kp_lateral / kp_heading
    recentre_kp_lateral: float = 0.0  # [1/s]
    recentre_kp_heading: float = 0.0  # [1/s]
    # a car more than commit_offset m off its lane centre and heading toward the neighbouring lane
    # on that side targets that lane when MOBIL's safety criterion holds there, gain or not
    # (completes a lane change begun by someone else: the planner); 0 = off
    commit_offset: float = 0.0  # [m]
    # the lane the ego's heading carries it into within this time [s], if not its own, also bounds
    # its acceleration (IDM behind that lane's leader): a car someone else steers toward a slower
    # leader brakes for it before it arrives (the planner's lane changes; docs/PLANNER.md); 0 = off
    heading_lookahead: float = 0.0  # [s]
    std: float = 0.05  # Sigma_eps of eq. pi_R, in normalised action units

    def validate(self) -> None:
        for name in (
            "v0",
            "time_wanted",
            "acc_max",
            "comfort_dec",
            "delta",
            "distance_wanted",
            "kp_lateral",
            "kp_heading",
        ):
            check_range(f"rule.{name}", getattr(self, name), 0.0, lo_open=True)
        for name in ("recentre_kp_lateral", "recentre_kp_heading", "commit_offset"):
            check_range(f"rule.{name}", getattr(self, name), 0.0)
        check_range("rule.heading_lookahead", self.heading_lookahead, 0.0, 10.0)
        check_range("rule.politeness", self.politeness, 0.0, 1.0)
        check_range("rule.b_safe", self.b_safe, 0.0)
        check_range("rule.std", self.std, 0.0, 1.0, lo_open=True)


def exploring_rule_config(
    base: RuleExpertConfig, *, v0: float, time_wanted: float, **overrides: Any
) -> RuleExpertConfig:
    """The aggressive IDM-MOBIL that exploration drives with (the training prefill and the offline
    collection): ``base`` with a desired speed ``v0`` [m/s] above the traffic's, a short time
    headway [s] and any further overrides (validated as any config)."""
    return replace(base, v0=float(v0), time_wanted=float(time_wanted), **overrides)


def idm_acceleration(
    v: torch.Tensor,
    v_front: torch.Tensor,
    gap: torch.Tensor,
    has_front: torch.Tensor,
    cfg: RuleExpertConfig,
    v0: torch.Tensor | float | None = None,
) -> torch.Tensor:
    """IDM acceleration [m/s^2] of a vehicle at speed ``v`` behind a leader ``gap`` m ahead.

    ``gap`` is centre to centre; ``has_front`` masks the interaction term.
    ``s* = s0 + max(0, v T + v (v - v_front) / (2 sqrt(a b)))``.
    """
    v0_t = cfg.v0 if v0 is None else v0
    v_pos = v.clamp(min=0.0)
    free = cfg.acc_max * (1.0 - (v_pos / v0_t) ** cfg.delta)
    dyn = v_pos * cfg.time_wanted + v_pos * (v - v_front) / (2.0 * math.sqrt(cfg.acc_max * cfg.comfort_dec))
    s_star = cfg.distance_wanted + dyn.clamp(min=0.0)
    interaction = cfg.acc_max * (s_star / gap.clamp(min=1e-2)) ** 2
    return free - torch.where(has_front, interaction, torch.zeros_like(interaction))


class RuleExpert:
    """``g_IDM-MOBIL(o)``: normalised observation ``(..., D)`` -> action ``(..., 2)`` in [-1, 1]."""

    def __init__(self, layout: Layout = DEFAULT_LAYOUT, cfg: RuleExpertConfig | None = None) -> None:
        self.layout = layout
        self.cfg = cfg or RuleExpertConfig()
        off, scale = layout.offsets_scales()
        self._offset = torch.as_tensor(off, dtype=torch.float32)
        self._scale = torch.as_tensor(scale, dtype=torch.float32)

    def __call__(self, obs: torch.Tensor) -> torch.Tensor:
        return self.decide(obs)[0]

    def distribution_params(self, obs: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Mean and std of the tight Gaussian ``pi_R(a | o) = N(g(o), Sigma_eps)`` (eq. pi_R)."""
        mean = self(obs)
        return mean, torch.full_like(mean, self.cfg.std)

    def decide(self, obs: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Return ``(action (..., 2), target_lane (...,) long)``.

        Longer than 60 lines on purpose: one vectorised pass in the order IDM-MOBIL defines it
        (leader and follower per lane, IDM in every lane, MOBIL's lane choice, the longitudinal and
        the lateral command), whose sections share some twenty per-lane tensors."""
        lay, cfg = self.layout, self.cfg
        if obs.shape[-1] != lay.obs_dim:
            raise ValueError(f"observation has {obs.shape[-1]} features, layout expects {lay.obs_dim}")
        lead_shape = obs.shape[:-1]
        o = obs.reshape(-1, lay.obs_dim).to(torch.float32)
        raw = o * self._scale.to(o.device) + self._offset.to(o.device)
        n_lanes, w = lay.lanes_count, lay.lane_width

        y, vx, vy = raw[:, 1], raw[:, 2], raw[:, 3]
        heading = torch.atan2(raw[:, 5], raw[:, 4])
        v = torch.sqrt(vx**2 + vy**2)
        nb = raw[:, FEATURES_PER_VEHICLE:].reshape(-1, lay.n_neighbours, FEATURES_PER_VEHICLE)
        nb_norm = o[:, FEATURES_PER_VEHICLE:].reshape(-1, lay.n_neighbours, FEATURES_PER_VEHICLE)
        present = nb_norm[..., 4] ** 2 + nb_norm[..., 5] ** 2 > 0.5  # (B, K)
        dx, dy, dvx = nb[..., 0], nb[..., 1], nb[..., 2]
        v_nb = vx[:, None] + dvx  # neighbours' longitudinal speed

        # -- who is where: leader / follower per lane ------------------------------------
        centres = torch.arange(n_lanes, device=o.device, dtype=o.dtype) * w  # (L,)
        y_nb = y[:, None] + dy  # (B, K)
        member = (y_nb[..., None] - centres).abs() <= w / 2 + cfg.lane_margin  # (B, K, L)
        member &= present[..., None]
        ahead = member & (dx[..., None] >= 0)
        behind = member & (dx[..., None] < 0)
        d_lead = torch.where(ahead, dx[..., None], torch.full_like(member, _INF, dtype=o.dtype))
        d_lead, i_lead = d_lead.min(dim=1)  # (B, L)
        has_lead = d_lead < _INF / 2
        v_lead = torch.gather(v_nb, 1, i_lead)
        d_fol = torch.where(behind, dx[..., None], torch.full_like(member, -_INF, dtype=o.dtype))
        d_fol, i_fol = d_fol.max(dim=1)
        has_fol = d_fol > -_INF / 2
        v_fol = torch.gather(v_nb, 1, i_fol)
        if cfg.assume_unseen_follower:
            dist = torch.sqrt(dx**2 + dy**2)
            full = present.all(dim=1)
            r_k = torch.where(present, dist, torch.zeros_like(dist)).max(dim=1).values
            phantom = full[:, None] & ~has_fol
            d_fol = torch.where(phantom, -r_k[:, None].expand_as(d_fol), d_fol)
            v_fol = torch.where(phantom, (v + cfg.unseen_follower_dv)[:, None].expand_as(v_fol), v_fol)
            has_fol = has_fol | phantom
        gap_overlap = VEHICLE_LENGTH + cfg.overlap_margin
        overlap = (has_lead & (d_lead < gap_overlap)) | (has_fol & (-d_fol < gap_overlap))

        # -- IDM in every lane -------------------------------------------------------------
        vL = v[:, None].expand(-1, n_lanes)
        a_lane = idm_acceleration(vL, v_lead, d_lead, has_lead, cfg)  # ego behind each lane's leader
        lane = torch.round(y / w).clamp(0, n_lanes - 1).long()  # current lane
        a_cur = torch.gather(a_lane, 1, lane[:, None]).squeeze(1)

        # -- MOBIL between the current lane and its neighbours ------------------------------
        # new follower behind the ego in lane l'
        a_fol_pred = idm_acceleration(
            v_fol, vL, -d_fol, torch.ones_like(has_fol), cfg, v0=v_fol.clamp(min=1.0)
        )
        a_fol_pred = torch.where(has_fol, a_fol_pred, torch.zeros_like(a_fol_pred))
        safe = (a_fol_pred >= -cfg.b_safe) & (a_lane >= -cfg.b_safe) & ~overlap
        gain = a_lane - a_cur[:, None]
        if cfg.politeness > 0:
            # MOBIL's courtesy term, for the new follower only (the old follower gains from a
            # change and is left out, which errs toward staying)
            a_fol_now = idm_acceleration(
                v_fol, v_lead, d_lead - d_fol, has_lead, cfg, v0=v_fol.clamp(min=1.0)
            )
            gain = gain + cfg.politeness * torch.where(
                has_fol, a_fol_pred - a_fol_now, torch.zeros_like(gain)
            )
        lane_ids = torch.arange(n_lanes, device=o.device)
        adjacent = (lane_ids[None, :] - lane[:, None]).abs() == 1
        candidate = adjacent & safe & (gain >= cfg.gain_threshold)
        score = torch.where(candidate, gain, torch.full_like(gain, -_INF))
        best_gain, best_lane = score.max(dim=1)
        target = torch.where(best_gain > -_INF / 2, best_lane, lane)
        if cfg.commit_offset > 0.0:
            offset = y - lane.to(o.dtype) * w
            side = torch.sign(offset).long()
            toward = (lane + side).clamp(0, n_lanes - 1)
            commit = (
                (offset.abs() > cfg.commit_offset)
                & (torch.sign(heading).long() == side)
                & (toward != lane)
                & torch.gather(safe, 1, toward[:, None]).squeeze(1)
            )
            target = torch.where(commit, toward, target)

        # -- longitudinal command ----------------------------------------------------------
        a_target = torch.gather(a_lane, 1, target[:, None]).squeeze(1)
        acc = torch.where(target != lane, torch.minimum(a_cur, a_target), a_cur)
        if cfg.heading_lookahead > 0.0:  # also behind the leader of the lane the heading drifts into
            y_ahead = y + v * torch.sin(heading) * cfg.heading_lookahead
            drift = torch.round(y_ahead / w).clamp(0, n_lanes - 1).long()
            a_drift = torch.gather(a_lane, 1, drift[:, None]).squeeze(1)
            acc = torch.where(drift != lane, torch.minimum(acc, a_drift), acc)

        # -- lateral command: highway-env's steering_control toward the target lane centre --
        v_safe = torch.where(v.abs() > 1e-2, v, torch.full_like(v, 1e-2))
        lat_err = y - target.to(o.dtype) * w

        def steer_gain(change: float, recentre: float) -> torch.Tensor | float:
            # the rule expert runs inside the planner's imagination: no per-row gains unless asked
            if recentre and recentre != change:
                return torch.where(target == lane, recentre, change)  # lane keeping: its own gain
            return change

        kp_lat = steer_gain(cfg.kp_lateral, cfg.recentre_kp_lateral)
        kp_head = steer_gain(cfg.kp_heading, cfg.recentre_kp_heading)
        lat_speed_cmd = -kp_lat * lat_err
        heading_cmd = torch.asin((lat_speed_cmd / v_safe).clamp(-1.0, 1.0))
        heading_ref = heading_cmd.clamp(-math.pi / 4, math.pi / 4)
        err = torch.remainder(heading_ref - heading + math.pi, 2 * math.pi) - math.pi
        heading_rate = kp_head * err
        slip = torch.asin((VEHICLE_LENGTH / 2 / v_safe * heading_rate).clamp(-1.0, 1.0))
        steer = torch.atan(2 * torch.tan(slip))

        a_norm, s_norm = lay.physical_to_action(acc, steer)
        action = torch.stack([a_norm, s_norm], dim=-1).clamp(-1.0, 1.0)
        return action.reshape(*lead_shape, 2), target.reshape(lead_shape)
