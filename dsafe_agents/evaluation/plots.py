"""Figures of the benchmark: ρ sweeps (Fig. 4b, 5a), ρ_min trade-off (Fig. 5b), command traces (Fig. 10), a
handover episode as a GIF (Fig. 6, 9) and the alert's lead against its false alerts.

The ρ sweep replans from the situations recorded at each trigger of the
benchmark: for every ρ it runs partial diffusion from the recorded human
plan, with and without guidance, and measures the plans' mean distance to
the human plan and to the guided copilot's own plan (ρ = 1), and the
fraction of plans whose surrogate rollout leaves the safe set (R <= 0, Eq. 3).
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np

CAPTION_LINE_PX = 12  # height of one caption line of a frame (PIL's default bitmap font)


def _plt():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def _save(fig: Any, path: Path) -> Path:
    """Write ``fig`` to ``path`` (PNG, 110 dpi) and close it."""
    fig.savefig(path, dpi=110)
    _plt().close(fig)
    return path


def rho_sweep(
    contexts: list[dict[str, Any]],
    models: tuple[Any, Any, Any],
    rhos: np.ndarray,
    config: Any,
    samples: int = 8,
    sampler: Any = None,
    seed: int = 0,
    env_kwargs: dict[str, Any] | None = None,
) -> dict[str, np.ndarray]:
    """Deviation from the human / copilot plan and unsafe rate against ρ, with and without guidance.

    The plans are the ``samples`` guided draws the controller's selection chooses from
    (:meth:`~dsafe_agents.controller.selection.PlanRequest.draws`) under ``config``'s (a ``SharedAutonomyConfig``)
    guidance and margin sections. "Without guidance" is the copilot's prior alone (λ0 = 0 and no smoothness term),
    as ``no_guidance``.
    """
    import dataclasses

    import gymnasium as gym
    import torch

    import dsafe_env  # noqa: F401
    from dsafe_agents.controller.selection import PlanRequest
    from dsafe_agents.guidance import GuidanceConfig
    from dsafe_agents.partial_diffusion import fit_horizon
    from dsafe_agents.risk import ReplanContext, horizon_certificate

    _, cp, dyn = models
    off = GuidanceConfig.off()  # the copilot's prior alone, as no_guidance
    selection = dataclasses.replace(config.selection, candidates=samples)
    env = gym.make("DSafeCarRacing-v0", **(env_kwargs or {}))
    gen = torch.Generator().manual_seed(seed)
    keys = ("ade_human", "ade_copilot", "unsafe_guided", "unsafe_plain")
    out = {k: np.zeros((len(contexts), len(rhos))) for k in keys}
    for i, c in enumerate(contexts):
        env.reset(seed=c["seed"])
        cert = env.unwrapped.certificate
        human = fit_horizon(torch.as_tensor(c["human_plan"], dtype=torch.float32), cp.config.t_pred)
        context = ReplanContext(c["state"], cert, dyn, c["prev_action"])

        def draws(rho: float, guidance: Any, c: dict = c, context: Any = context, human: Any = human) -> torch.Tensor:
            return PlanRequest(cp, c["copilot_window"], context, rho, human if rho < 1.0 else None, guidance,
                               sampler, selection, config.margin, generator=gen).draws()

        ref = draws(1.0, config.guidance).mean(0)
        for j, rho in enumerate(rhos):
            for key, cfg in (("unsafe_guided", config.guidance), ("unsafe_plain", off)):
                plans = draws(float(rho), cfg)
                r = horizon_certificate(cert, dyn, c["state"], plans, c["prev_action"]).detach()
                out[key][i, j] = float((r <= 0).float().mean())
                if key == "unsafe_guided":
                    out["ade_human"][i, j] = float((plans - human).norm(dim=-1).mean())
                    out["ade_copilot"][i, j] = float((plans - ref).norm(dim=-1).mean())
    env.close()
    return out


def plot_rho_sweep(rhos: np.ndarray, sweep: dict[str, np.ndarray], out_dir: Path) -> list[Path]:
    """Fig. 4b (deviation against ρ) and Fig. 5a (unsafe rate against ρ, with and without guidance)."""
    plt = _plt()
    paths = []
    fig, ax = plt.subplots(figsize=(5, 3.5))
    for key, label, color in (("ade_human", "to the human plan", "tab:blue"), ("ade_copilot", "to the copilot plan",
                                                                               "tab:red")):
        m, s = sweep[key].mean(0), sweep[key].std(0)
        ax.plot(rhos, m, "o-", color=color, label=label)
        ax.fill_between(rhos, m - s, m + s, color=color, alpha=0.15)
    ax.set_xlabel("forward-diffusion ratio ρ")
    ax.set_ylabel("mean action distance")
    ax.set_title(f"partial diffusion: deviation vs ρ ({len(sweep['ade_human'])} triggers)")
    ax.legend()
    fig.tight_layout()
    paths.append(_save(fig, out_dir / "rho_sweep.png"))
    fig, ax = plt.subplots(figsize=(5, 3.5))
    for key, label, color in (("unsafe_guided", "with guidance", "tab:blue"), ("unsafe_plain", "without guidance",
                                                                               "tab:red")):
        ax.plot(rhos, 100 * sweep[key].mean(0), "o-", color=color, label=label)
    ax.set_xlabel("forward-diffusion ratio ρ")
    ax.set_ylabel("unsafe plans (%)")
    ax.set_title("safety violation rate vs ρ (surrogate rollout, R ≤ 0)")
    ax.legend()
    fig.tight_layout()
    paths.append(_save(fig, out_dir / "unsafe_vs_rho.png"))
    return paths


def plot_rho_min(rows: list[dict[str, float]], out_dir: Path) -> Path:
    """Fig. 5b: handover jerk and unsafe (failed-handover) rate against ρ_min."""
    plt = _plt()
    x = [r["rho_min"] for r in rows]
    fig, ax = plt.subplots(figsize=(5, 3.5))
    ax.plot(x, [r["jerk"] for r in rows], "o-", color="tab:blue", label="jerk (Eq. 15)")
    ax.set_xlabel("ρ_min")
    ax.set_ylabel("jerk", color="tab:blue")
    ax2 = ax.twinx()
    ax2.plot(x, [100 * r["unsafe"] for r in rows], "s-", color="tab:red", label="unsafe handovers")
    ax2.set_ylabel("unsafe handovers (%)", color="tab:red")
    ax.set_title("ρ_min trade-off")
    fig.tight_layout()
    return _save(fig, out_dir / "rho_min_tradeoff.png")


def plot_tradeoff(rows: list[dict[str, Any]], chosen: dict[str, Any] | None, out_dir: Path) -> Path:
    """Each trigger's curve: prevented failures against false takeovers as its threshold varies, chosen point marked."""
    plt = _plt()
    fig, ax = plt.subplots(figsize=(5.5, 4.2))
    for name in dict.fromkeys(r["curve"] for r in rows):
        pts = [r for r in rows if r["curve"] == name]
        x = [100 * r["false_takeover_rate"] for r in pts]
        y = [100 * r["prevented_rate"] for r in pts]
        ax.plot(x, y, "o-", label=f"{name} ({pts[0]['parameter'].split('.')[-1]})")
        for r, xi, yi in zip(pts, x, y, strict=True):
            ax.annotate(f"{r['value']}", (xi, yi), textcoords="offset points", xytext=(4, -10), fontsize=7)
    if chosen is not None:
        ax.plot([100 * chosen["false_takeover_rate"]], [100 * chosen["prevented_rate"]], "k*", markersize=14,
                label=f"shipped: {chosen['curve']} = {chosen['value']}")
    ax.set_xlabel("false takeovers (% of drives that never needed one)")
    ax.set_ylabel("failures prevented (% of drives that fail alone)")
    ax.set_xlim(-2, 102)
    ax.set_ylim(-2, 102)
    ax.legend(fontsize=7, loc="lower right")
    ax.set_title("trigger trade-off on the validation drives")
    fig.tight_layout()
    return _save(fig, out_dir / "trigger_tradeoff.png")


def plot_command_traces(traces: dict[str, dict[str, Any]], out_dir: Path, title: str) -> Path:
    """Fig. 10: steering and longitudinal commands and ρ around the handover window, one line per method."""
    plt = _plt()
    fig, (*axes, rho_ax) = plt.subplots(3, 1, figsize=(6, 6), sharex=True)
    colors = {"diffusion_safe": "tab:blue", "simple_blend": "tab:orange", "hard_switch": "tab:green",
              "no_guidance": "tab:purple"}
    for method, tr in traces.items():
        ex = np.asarray(tr["executed"])
        s, e = tr["window"]
        lo, hi = max(0, s - 10), min(len(ex), e + 11)
        t = (np.arange(lo, hi) - s) * 0.1
        for d, ax in enumerate(axes):
            ax.plot(t, ex[lo:hi, d], color=colors.get(method), label=method)
        rho_ax.plot(t, np.asarray(tr["rho"])[lo:hi], color=colors.get(method))
        axes[0].axvline((e - s) * 0.1, color=colors.get(method), ls=":", lw=0.8)
    hum = np.asarray(next(iter(traces.values()))["human"])
    s, e = next(iter(traces.values()))["window"]
    lo, hi = max(0, s - 10), min(len(hum), e + 11)
    for d, ax in enumerate(axes):
        ax.plot((np.arange(lo, hi) - s) * 0.1, hum[lo:hi, d], color="grey", ls="--", label="human command")
        ax.axvline(0, color="k", lw=0.8)
    axes[0].set_ylabel("steering a_s")
    axes[1].set_ylabel("longitudinal a_v")
    rho_ax.set_ylabel("ρ")
    rho_ax.axvline(0, color="k", lw=0.8)
    rho_ax.set_xlabel("time from trigger (s); dotted: ρ reaches 1")
    axes[0].legend(fontsize=7, loc="best")
    axes[0].set_title(title)
    fig.tight_layout()
    return _save(fig, out_dir / "command_traces.png")


def plot_alert_curve(points: list[dict[str, Any]], *, level: float, path: Path) -> Path:
    """Lead against false alerts as the alert level varies (:func:`~dsafe_agents.evaluation.alerts.alert_curve`):
    the share of fine drives alerted on x, the share of the failures whose cause began 1 s or more before them
    alerted 1 s ahead and the median lead on y, the configured ``level`` marked."""
    plt = _plt()
    fig, (left, right) = plt.subplots(1, 2, figsize=(9, 3.6))
    x = [100 * p["false_alerts"] for p in points]
    for ax, key, scale, label in ((left, "early_alerts", 100, "alerted ≥ 1 s ahead (% of causes ≥ 1 s ahead)"),
                                  (right, "lead_median_s", 1, "alert lead, median (s)")):
        y = [np.nan if p[key] is None else scale * p[key] for p in points]
        ax.plot(x, y, "o-", ms=3)
        shipped = [i for i, p in enumerate(points) if abs(p["level"] - level) < 1e-9]
        for i in shipped:
            ax.plot(x[i], y[i], "r*", ms=12, label=f"shipped level {level:g}")
        ax.set_xlabel("fine drives alerted (%)")
        ax.set_ylabel(label)
        ax.grid(alpha=0.3)
    left.legend(fontsize=8, loc="best")
    fig.suptitle("The alert: lead against false alerts, one point per alert level", fontsize=10)
    fig.tight_layout()
    return _save(fig, path)


def caption_frame(frame: np.ndarray, info: dict[str, Any]) -> np.ndarray:
    """``frame`` with a caption strip on top: phase, ρ, the trigger's score, the alert (in amber while raised) and
    the human's command beside the executed one (``[steer, longitudinal]``), so that a viewer sees when and how
    control passed."""
    from PIL import Image, ImageDraw

    a = info["assist"]
    human, executed = np.asarray(info["human_action"]), np.asarray(info["executed_action"])
    lines = (f"{a['phase']:8s}  rho {a['rho']:.2f}  score {a['risk']:.2f}  {alert_text(a)}",
             f"human    steer {human[0]:+.2f}  long {human[1]:+.2f}",
             f"executed steer {executed[0]:+.2f}  long {executed[1]:+.2f}")
    strip = CAPTION_LINE_PX * len(lines) + 4
    image = Image.new("RGB", (frame.shape[1], frame.shape[0] + strip), (0, 0, 0))
    image.paste(Image.fromarray(np.ascontiguousarray(frame[..., :3])), (0, strip))
    draw = ImageDraw.Draw(image)
    colour = (90, 160, 255) if a["active"] else ALERT_COLOUR if a.get("alert") else (255, 255, 255)
    for i, text in enumerate(lines):
        draw.text((4, 2 + CAPTION_LINE_PX * i), text, fill=colour)
    return np.asarray(image)


ALERT_COLOUR = (255, 176, 0)  # amber: the driver is warned


def alert_text(assist: dict[str, Any]) -> str:
    """The alert as a HUD line: ``ALERT 1.2 s (p 0.87)`` while one is raised, else ``""``."""
    alert = assist.get("alert")
    return "" if not alert else f"ALERT {alert['time_to_failure_s']:.1f} s (p {alert['probability']:.2f})"


def write_gif(frames: list[np.ndarray], path: Path, fps: int = 10, max_side: int = 480) -> Path:
    """Save frames as a GIF, downscaled so that the longer side is at most ``max_side`` pixels."""
    import imageio.v2 as imageio

    if not frames:
        raise ValueError("no frames to write")
    stride = max(1, int(np.ceil(max(frames[0].shape[:2]) / max_side)))
    imageio.mimsave(path, [f[::stride, ::stride] for f in frames], duration=1.0 / fps, loop=0)
    return path


def plot_sampled_plans(xy: np.ndarray, true_xy: np.ndarray, state: np.ndarray, path: Path, title: str, n: int = 4,
                       ) -> Path:
    """Rolled-out sampled plans (thin) and the recorded future (black) of ``n`` windows, in the car's frame."""
    plt = _plt()
    idx = np.linspace(0, len(xy) - 1, n).round().astype(int)
    fig, axes = plt.subplots(1, n, figsize=(3.2 * n, 3.4))
    for ax, i in zip(np.atleast_1d(axes), idx, strict=True):
        x0, y0, th = (float(v) for v in state[i, :3])
        c, s = np.cos(th), np.sin(th)

        def ego(p, x0=x0, y0=y0, c=c, s=s):  # forward = up, right = right
            d = p - np.array([x0, y0])
            return np.stack([d[..., 0] * s - d[..., 1] * c, d[..., 0] * c + d[..., 1] * s], -1)

        for k in range(xy.shape[1]):
            e = ego(xy[i, k])
            ax.plot(e[:, 0], e[:, 1], lw=0.8, alpha=0.6)
        e = ego(true_xy[i])
        ax.plot(e[:, 0], e[:, 1], "k-", lw=2, label="recorded")
        ax.plot([0], [0], "bs")
        ax.set_aspect("equal", adjustable="datalim")
        ax.set_title(f"window {i}", fontsize=8)
    np.atleast_1d(axes)[0].legend(fontsize=7, loc="lower left")
    fig.suptitle(title, fontsize=9)
    fig.tight_layout()
    fig.savefig(path, dpi=90)
    plt.close(fig)
    return path
