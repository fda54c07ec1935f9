"""The mechanism figures of the paper from recorded decisions (``wmrmoe record plans``), without Ray.

``wmrmoe report plans DIR [--out FIGDIR] [--episode E] [--steps 1,15,30,45]``

From ``DIR/plans.npz`` and ``DIR/meta.json`` (:mod:`wmrmoe_ray.offline.record_plans`), writes to
``FIGDIR`` (default ``DIR``) and prints:

- ``modes.png`` (paper Fig. "WM_horizon"): at decisions ``--steps`` of one episode, the first-
  iteration candidates in the steering-acceleration plane coloured by expert, the final elites,
  the final GMM's components as 2-sigma ellipses of their first action (shaded by weight), the
  executed action, and the one-Gaussian CEM shadow's Gaussian and executed mean on the same state.
  The episode is ``--episode`` or, by default, the one with the most decisions with two distinct
  modes (below).
- The **between-modes count** over every recorded decision. A decision's *modes* are its final
  GMM's components of weight >= 0.1; two of them are *distinct* when their first-action means are
  at least 2 pooled standard deviations apart (``|(mu_i - mu_j) / s_ij|``, ``s_ij^2 = (sigma_i^2 +
  sigma_j^2) / 2`` per action dimension). An action *falls between* a distinct pair when its
  projection on the segment ``mu_i -> mu_j`` lies in [0.25, 0.75], it is within one pooled standard
  deviation of that projection (on the segment, not beside it) and more than one standard deviation
  (normalised distance) from both means: an average of the two, not a third option. Over the
  decisions with a distinct pair, the table gives how often CEM's executed mean and GMM-CCEM's
  executed action fall between one.
- ``routing_episode.png`` (paper Figs. "MoE_Episode", "MoE_step"): within the episode, the router's
  weight on each expert and each expert's share of the final elites against time, with ``U_t``.
- ``fidelity.png`` and the fidelity table: the world model's open-loop prediction from each
  decision's posterior along the executed actions, against the real future, per horizon step k:
  mean absolute error of the ego's lateral position and speed and of the nearest neighbour's
  relative position (where that slot holds a vehicle in the real observation), in metres and m/s,
  beside the constant-velocity reference (each quantity extrapolated with the observed
  velocities); and the mean predicted against the realised per-step cost, over all decisions and
  over those within 10 steps before a collision. Row k = 0 is the reconstruction: each posterior
  decoded against the observation it was inferred from (the floor of the prediction error).

``plans.md`` collects the tables; ``plans.json`` the figures' numbers.
"""

from __future__ import annotations

import argparse
import json
import sys
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

from wmrmoe_ray.core.experts import EXPERT_NAMES
from wmrmoe_ray.core.layout import Layout
from wmrmoe_ray.core.layout import present as layout_present

MODE_WEIGHT = 0.1  # a component of at least this weight is a mode
DISTINCT = 2.0  # pooled standard deviations between two distinct modes
BETWEEN = (0.25, 0.75)  # projection on the segment between two modes
PRE_CRASH = 10  # steps before a collision
COLORS = {"rl": "tab:blue", "memory": "tab:green", "rule": "tab:red"}


class PlansError(ValueError):
    pass


def load(directory: str | Path) -> tuple[dict[str, np.ndarray], dict[str, Any]]:
    d = Path(directory)
    plans, meta = d / "plans.npz", d / "meta.json"
    if not plans.is_file() or not meta.is_file():
        raise PlansError(
            f"{d}: no plans.npz and meta.json; record them with `wmrmoe record plans --policy RUN --out {d}`."
        )
    try:
        with np.load(plans) as z:
            arrays = {k: z[k] for k in z.files}
        info = json.loads(meta.read_text())
    except Exception as exc:  # a damaged zip or JSON
        raise PlansError(f"{d}: unreadable recording ({exc}); record it again.") from exc
    return arrays, info


# -- modes ----------------------------------------------------------------------------------
def distinct_pairs(weights: np.ndarray, means: np.ndarray, stds: np.ndarray) -> list[tuple[int, int]]:
    """Pairs of distinct modes of one decision's GMM: ``weights (M,)``, first-action ``means`` and
    ``stds`` ``(M, A)``."""
    modes = [i for i in range(len(weights)) if weights[i] >= MODE_WEIGHT]
    pairs = []
    for a, i in enumerate(modes):
        for j in modes[a + 1 :]:
            pooled = np.sqrt((stds[i] ** 2 + stds[j] ** 2) / 2.0)
            if np.linalg.norm((means[i] - means[j]) / pooled) >= DISTINCT:
                pairs.append((i, j))
    return pairs


def falls_between(
    x: np.ndarray, means: np.ndarray, stds: np.ndarray, pairs: Sequence[tuple[int, int]]
) -> bool:
    """Whether action ``x (A,)`` lies between the two modes of one of ``pairs`` (module docstring)."""
    for i, j in pairs:
        seg = means[j] - means[i]
        lam = float(np.dot(x - means[i], seg) / max(float(np.dot(seg, seg)), 1e-12))
        far = min(np.linalg.norm((x - means[i]) / stds[i]), np.linalg.norm((x - means[j]) / stds[j])) > 1.0
        pooled = np.sqrt((stds[i] ** 2 + stds[j] ** 2) / 2.0)
        on_segment = np.linalg.norm((x - (means[i] + lam * seg)) / pooled) <= 1.0
        if BETWEEN[0] <= lam <= BETWEEN[1] and far and on_segment:
            return True
    return False


def mode_stats(a: dict[str, np.ndarray]) -> dict[str, Any]:
    """The between-modes count over every decision (module docstring)."""
    n = len(a["t"])
    multi = cem_between = gmm_between = 0
    per_episode: dict[int, int] = {}
    for r in range(n):
        means, stds = a["gmm_means"][r, :, 0], a["gmm_stds"][r, :, 0]
        pairs = distinct_pairs(a["gmm_weights"][r], means, stds)
        if not pairs:
            continue
        multi += 1
        per_episode[int(a["episode"][r])] = per_episode.get(int(a["episode"][r]), 0) + 1
        cem_between += falls_between(a["cem_action"][r], means, stds, pairs)
        gmm_between += falls_between(a["action"][r], means, stds, pairs)
    return {
        "decisions": n,
        "with_distinct_modes": multi,
        "cem_between": cem_between,
        "gmm_ccem_between": gmm_between,
        "cem_between_share": cem_between / multi if multi else float("nan"),
        "gmm_ccem_between_share": gmm_between / multi if multi else float("nan"),
        "multi_mode_decisions_per_episode": per_episode,
    }


def pick_episode(a: dict[str, np.ndarray], stats: dict[str, Any]) -> int:
    counts = stats["multi_mode_decisions_per_episode"]
    if counts:
        return int(max(counts, key=lambda e: (counts[e], -e)))
    return int(a["episode"][0])


def _rows_of(a: dict[str, np.ndarray], episode: int) -> np.ndarray:
    rows = np.flatnonzero(a["episode"] == episode)
    if not len(rows):
        raise PlansError(
            f"episode {episode} is not in the recording (episodes {sorted(set(a['episode'].tolist()))})."
        )
    return rows[np.argsort(a["t"][rows])]


def plot_modes(a: dict[str, np.ndarray], episode: int, steps: Sequence[int], path: Path) -> list[int]:
    """``modes.png``; returns the decision times drawn (``steps`` within the episode)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.patches import Ellipse

    rows = _rows_of(a, episode)
    times = [t for t in steps if t < len(rows)] or [0]
    fig, axes = plt.subplots(1, len(times), figsize=(4.2 * len(times), 4.2), squeeze=False)
    for ax, t in zip(axes[0], times, strict=True):
        r = rows[t]
        cand, exp = a["candidate_first_actions"][r].astype(np.float32), a["candidate_expert"][r]
        for k, name in enumerate(EXPERT_NAMES):
            sel = exp == k
            if sel.any():
                ax.scatter(
                    cand[sel, 1],
                    cand[sel, 0],
                    s=4,
                    alpha=0.35,
                    color=COLORS[name],
                    label=f"{name} candidates",
                )
        el = a["elite_first_actions"][r]
        ax.scatter(
            el[:, 1], el[:, 0], s=14, facecolors="none", edgecolors="k", linewidths=0.6, label="elites"
        )
        w, mu, sd = a["gmm_weights"][r], a["gmm_means"][r, :, 0], a["gmm_stds"][r, :, 0]
        for m in range(len(w)):
            ax.add_patch(
                Ellipse(
                    (mu[m, 1], mu[m, 0]),
                    4 * sd[m, 1],
                    4 * sd[m, 0],
                    fill=False,
                    lw=0.8 + 2.5 * float(w[m]),
                    color="purple",
                    alpha=0.3 + 0.7 * float(w[m]),
                )
            )
        cm, cs = a["cem_mean"][r, 0], a["cem_std"][r, 0]
        ax.add_patch(
            Ellipse((cm[1], cm[0]), 4 * cs[1], 4 * cs[0], fill=False, lw=1.2, ls="--", color="orange")
        )
        ax.scatter(
            [a["action"][r, 1]],
            [a["action"][r, 0]],
            marker="*",
            s=160,
            color="purple",
            label="GMM-CCEM executed",
        )
        ax.scatter(
            [a["cem_action"][r, 1]],
            [a["cem_action"][r, 0]],
            marker="X",
            s=90,
            color="orange",
            label="CEM mean",
        )
        ax.set_xlim(-1.05, 1.05)
        ax.set_ylim(-1.05, 1.05)
        ax.set_xlabel("steering (normalised)")
        ax.set_title(f"t = {t} (U_t = {float(a['uncertainty'][r]):.1f} nats)")
    axes[0][0].set_ylabel("acceleration (normalised)")
    axes[0][-1].legend(fontsize=7, loc="lower right")
    fig.suptitle(f"Candidates, elites and the final GMM (2-sigma) vs one-Gaussian CEM, episode {episode}")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return times


def plot_routing(a: dict[str, np.ndarray], episode: int, path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    rows = _rows_of(a, episode)
    t = a["t"][rows]
    fig, ax = plt.subplots(figsize=(9, 3.6))
    for k, name in enumerate(EXPERT_NAMES):
        ax.plot(t, a["router_weights"][rows, k], color=COLORS[name], label=f"w_{name}")
        ax.plot(t, a["elite_share"][rows, k], color=COLORS[name], ls=":", lw=1, label=f"elite share {name}")
    ax.set_ylim(0, 1)
    ax.set_xlabel("step t (0.1 s)")
    ax.set_ylabel("router weight / elite share")
    ax2 = ax.twinx()
    ax2.plot(t, a["uncertainty"][rows], color="k", lw=1, alpha=0.6, label="U_t")
    ax2.set_ylabel("U_t [nats]")
    crash = np.flatnonzero(a["crashed"][rows])
    if len(crash):
        ax.axvline(t[crash[0]], color="k", ls="--", lw=0.8)
    ax.legend(fontsize=7, loc="upper left", ncol=3)
    ax2.legend(fontsize=7, loc="upper right")
    ax.set_title(f"Routing within episode {episode}")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def routing_summary(a: dict[str, np.ndarray], episode: int) -> dict[str, Any]:
    """Within the episode: the mean weights, and the correlation of the rule weight with U_t."""
    rows = _rows_of(a, episode)
    w, u = a["router_weights"][rows], a["uncertainty"][rows]
    rule = w[:, EXPERT_NAMES.index("rule")]
    corr = (
        float(np.corrcoef(rule, u)[0, 1])
        if len(rows) > 2 and np.std(rule) > 0 and np.std(u) > 0
        else float("nan")
    )
    return {
        "episode": episode,
        "steps": len(rows),
        "mean_weights": dict(zip(EXPERT_NAMES, w.mean(0).round(4).tolist(), strict=True)),
        "mean_elite_share": dict(
            zip(EXPERT_NAMES, a["elite_share"][rows].mean(0).round(4).tolist(), strict=True)
        ),
        "corr_w_rule_U": corr,
    }


# -- rollout fidelity ---------------------------------------------------------------------


def fidelity(a: dict[str, np.ndarray], meta: dict[str, Any]) -> dict[str, Any]:
    """Per horizon step k = 1..H: the model's and the constant-velocity errors, and the costs."""
    layout = Layout(
        **{k: tuple(v) if isinstance(v, list) else v for k, v in (meta.get("layout") or {}).items()}
    )
    dt = float(meta.get("dt", 0.1))
    H = a["pred_cost"].shape[1]
    index = {(int(e), int(t)): r for r, (e, t) in enumerate(zip(a["episode"], a["t"], strict=True))}
    pre = np.zeros(len(a["t"]), dtype=bool)  # within PRE_CRASH steps before a collision
    for r in np.flatnonzero(a["crashed"]):
        e, tc = int(a["episode"][r]), int(a["t"][r])
        for dt_back in range(PRE_CRASH):
            if (e, tc - dt_back) in index:
                pre[index[(e, tc - dt_back)]] = True
    now = layout.to_physical(a["obs"])
    quantities = {"ego_y_m": 1, "ego_vx_mps": 2, "nb_dx_m": 6, "nb_dy_m": 7}
    velocity = {"ego_y_m": 3, "ego_vx_mps": None, "nb_dx_m": 8, "nb_dy_m": 9}
    rows_out = []
    if "recon_obs" in a:  # k = 0: the posterior decoded against the observation it came from
        rec = layout.to_physical(a["recon_obs"].astype(np.float32))
        present = layout_present(a["obs"][:, 10], a["obs"][:, 11])
        row0: dict[str, Any] = {"k": 0, "decisions": len(a["t"])}
        for name, col in quantities.items():
            mask = present if name.startswith("nb_") else np.ones(len(a["t"]), dtype=bool)
            err = np.abs(rec[mask, col] - now[mask, col])
            row0[f"model_{name}"] = float(np.mean(err)) if mask.any() else float("nan")
            row0[f"cv_{name}"] = 0.0
        for key in ("pred_cost", "real_cost", "pre_crash_pred_cost", "pre_crash_real_cost"):
            row0[key] = float("nan")
        row0["pre_crash_decisions"] = 0
        rows_out.append(row0)
    for k in range(1, H + 1):
        real_rows = [index.get((int(e), int(t) + k - 1)) for e, t in zip(a["episode"], a["t"], strict=True)]
        ok = np.array([r is not None for r in real_rows])
        src = np.flatnonzero(ok)
        tgt = np.array([real_rows[r] for r in src], dtype=int)
        real = layout.to_physical(a["next_obs"][tgt])
        pred = layout.to_physical(a["pred_obs"][src, k - 1].astype(np.float32))
        present = layout_present(a["next_obs"][tgt, 10], a["next_obs"][tgt, 11])
        row: dict[str, Any] = {"k": k, "decisions": len(src)}
        for name, col in quantities.items():
            mask = present if name.startswith("nb_") else np.ones(len(src), dtype=bool)
            v = velocity[name]
            cv = now[src, col] + (now[src, v] * k * dt if v is not None else 0.0)
            row[f"model_{name}"] = (
                float(np.mean(np.abs(pred[mask, col] - real[mask, col]))) if mask.any() else float("nan")
            )
            row[f"cv_{name}"] = (
                float(np.mean(np.abs(cv[mask] - real[mask, col]))) if mask.any() else float("nan")
            )
        pc, rc = a["pred_cost"][src, k - 1], a["cost"][tgt]
        row["pred_cost"], row["real_cost"] = float(np.mean(pc)), float(np.mean(rc))
        p = pre[src]
        row["pre_crash_decisions"] = int(p.sum())
        row["pre_crash_pred_cost"] = float(np.mean(pc[p])) if p.any() else float("nan")
        row["pre_crash_real_cost"] = float(np.mean(rc[p])) if p.any() else float("nan")
        rows_out.append(row)
    return {"horizon": H, "rows": rows_out, "collisions": int(a["crashed"].sum())}


def plot_fidelity(fid: dict[str, Any], path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    rows = fid["rows"]
    k = [r["k"] for r in rows]
    names = (
        ("ego_y_m", "ego lateral position [m]"),
        ("ego_vx_mps", "ego speed [m/s]"),
        ("nb_dx_m", "nearest neighbour dx [m]"),
        ("nb_dy_m", "nearest neighbour dy [m]"),
    )
    fig, axes = plt.subplots(1, 5, figsize=(19, 3.4))
    for ax, (name, label) in zip(axes, names, strict=False):
        ax.plot(k, [r[f"model_{name}"] for r in rows], "o-", label="world model")
        ax.plot(k, [r[f"cv_{name}"] for r in rows], "s--", label="constant velocity")
        ax.set_title(f"|error|: {label}", fontsize=9)
        ax.set_xlabel("horizon step k")
    axes[0].legend(fontsize=8)
    ax = axes[4]
    ax.plot(k, [r["pred_cost"] for r in rows], "o-", label="predicted (all)")
    ax.plot(k, [r["real_cost"] for r in rows], "s--", label="realised (all)")
    ax.plot(
        k,
        [r["pre_crash_pred_cost"] for r in rows],
        "o-",
        label=f"predicted (<= {PRE_CRASH} before a collision)",
    )
    ax.plot(
        k,
        [r["pre_crash_real_cost"] for r in rows],
        "s--",
        label=f"realised (<= {PRE_CRASH} before a collision)",
    )
    ax.set_title("per-step cost at step k", fontsize=9)
    ax.set_xlabel("horizon step k")
    ax.legend(fontsize=7)
    fig.suptitle("Open-loop prediction along the executed actions against the real future")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


# -- tables ----------------------------------------------------------------------------------
def render(
    meta: dict[str, Any],
    stats: dict[str, Any],
    routing: dict[str, Any],
    fid: dict[str, Any],
    times: list[int],
) -> str:
    eps, pl = meta["episodes"], meta["planner"]
    succ = sum(e["success"] for e in eps)
    lines = [
        f"# Recorded decisions: {meta['policy']}",
        "",
        f"{meta['decisions']} decisions of {len(eps)} episodes at {meta['density']} density "
        f"(seed bank {meta['seed_bank']}); {succ} of {len(eps)} episodes succeeded; planner "
        f"H = {pl['horizon']}, N = {pl['candidates']}, I = {pl['iterations']}, M = {pl['components']}.",
        "",
        "## Modes (modes.png)",
        "",
        f"Episode {routing['episode']}, decisions at t = {', '.join(map(str, times))}.",
        "",
        "| decisions | with two distinct modes | CEM's executed mean between two modes "
        "| GMM-CCEM's executed action between two modes |",
        "|---|---|---|---|",
        f"| {stats['decisions']} | {stats['with_distinct_modes']} | {stats['cem_between']} "
        f"({100 * stats['cem_between_share']:.1f} %) | {stats['gmm_ccem_between']} "
        f"({100 * stats['gmm_ccem_between_share']:.1f} %) |",
        "",
        "## Routing within the episode (routing_episode.png)",
        "",
        "| expert | mean router weight | mean elite share |",
        "|---|---|---|",
    ]
    for name in EXPERT_NAMES:
        lines.append(
            f"| {name} | {routing['mean_weights'][name]:.3f} | {routing['mean_elite_share'][name]:.3f} |"
        )
    lines += [
        "",
        f"Correlation of the rule expert's weight with U_t over the episode's {routing['steps']} steps: "
        f"{routing['corr_w_rule_U']:.2f}.",
        "",
        "## Rollout fidelity (fidelity.png)",
        "",
        f"Open-loop from each decision along the executed actions; {fid['collisions']} collisions "
        "in the recording. Errors are mean absolute, model / constant velocity (CV).",
        "",
        "| k | decisions | ego y [m] | ego vx [m/s] | nb dx [m] | nb dy [m] "
        "| cost predicted / realised | before collisions: predicted / realised (decisions) |",
        "|---|---|---|---|---|---|---|---|",
    ]

    def pair(r: dict[str, Any], name: str) -> str:
        return f"{r['model_' + name]:.2f} / {r['cv_' + name]:.2f}"

    for r in fid["rows"]:
        lines.append(
            f"| {r['k']} | {r['decisions']} | {pair(r, 'ego_y_m')} | {pair(r, 'ego_vx_mps')} | "
            f"{pair(r, 'nb_dx_m')} | {pair(r, 'nb_dy_m')} | {r['pred_cost']:.3f} / {r['real_cost']:.3f} | "
            f"{r['pre_crash_pred_cost']:.3f} / {r['pre_crash_real_cost']:.3f} ({r['pre_crash_decisions']}) |"
        )
    return "\n".join(lines) + "\n"


FIGURES = ("modes", "routing_episode", "fidelity")


def build(
    directory: Path,
    out: Path,
    *,
    episode: int | None = None,
    steps: Sequence[int] = (1, 15, 30, 45),
    prefix: str = "",
) -> tuple[str, dict[str, str]]:
    """Write the figures (``prefix`` + name + ``.png``), ``plans.md`` and ``plans.json`` of the
    recording in ``directory`` to ``out``; returns the tables' markdown and the figure files."""
    a, meta = load(directory)
    stats = mode_stats(a)
    episode = pick_episode(a, stats) if episode is None else episode
    _rows_of(a, episode)
    out.mkdir(parents=True, exist_ok=True)
    files = {name: f"{prefix}{name}.png" for name in FIGURES}
    times = plot_modes(a, episode, steps, out / files["modes"])
    plot_routing(a, episode, out / files["routing_episode"])
    fid = fidelity(a, meta)
    plot_fidelity(fid, out / files["fidelity"])
    routing = routing_summary(a, episode)
    text = render(meta, stats, routing, fid, times)
    (out / f"{prefix}plans.md").write_text(text)
    record = {"modes": stats, "routing": routing, "fidelity": fid, "times": times}
    (out / f"{prefix}plans.json").write_text(json.dumps(record, indent=2))
    return text, files


def main(argv: Sequence[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="wmrmoe report plans", description=__doc__.splitlines()[0])
    p.add_argument("dir", type=Path, help="a `wmrmoe record plans --out` directory")
    p.add_argument("--out", type=Path, default=None, help="where the figures and tables go (default: DIR)")
    p.add_argument("--episode", type=int, default=None, help="the episode of the mode and routing figures")
    p.add_argument(
        "--steps", default="1,15,30,45", help="decision times of the mode figure (default: %(default)s)"
    )
    args = p.parse_args(argv)
    try:
        steps = [int(s) for s in args.steps.split(",") if s.strip()]
    except ValueError:
        p.error(f"--steps {args.steps!r}: give comma-separated step numbers, e.g. 1,15,30,45")
    if not steps or min(steps) < 0:
        p.error(f"--steps {args.steps!r}: give step numbers >= 0")
    try:
        text, _ = build(args.dir, args.out or args.dir, episode=args.episode, steps=steps)
    except PlansError as exc:
        p.error(str(exc))
    print(text)
    print(
        f"figures in {args.out or args.dir}/: modes.png, routing_episode.png, fidelity.png", file=sys.stderr
    )
    return 0


if __name__ == "__main__":
    sys.exit(main())
