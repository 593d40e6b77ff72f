"""Figs. 1–5 of the paper from the error tracks ``hil paper`` saved (matplotlib Agg, PNG, black-and-white
line styles as in the paper, log RSS where the paper uses it; time in h since the epoch, errors in km).

Each figure is drawn from seed 1 in the paper regime (MAGSAT: the shipped recording, realistic); the
tracks are the ``.npz`` files :class:`~hil.paper.jobs.TrackSink` filled, named in ``results.json``
relative to the work directory.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

from hil.paper.rows import MAGSAT_RECORDING_SEED, default_work

__all__ = ["draw_figures"]

#: Line colours and styles, in the order the curves of one figure take them.
STYLES = [("k", "-"), ("0.45", "--"), ("k", ":"), ("0.3", "-."), ("0.6", "-")]


def _load(path: str | None, work: Path | None = None) -> dict[str, Any] | None:
    """A saved track: ``path`` as results.json holds it, relative to the work directory ``work``."""
    import numpy as np

    if not path:
        return None
    full = Path(path) if work is None else Path(work) / path
    if not full.is_file():
        return None
    with np.load(full) as z:
        return {k: z[k] for k in z.files}


def _track_of(res: dict[str, Any], row_id: str, regime: str = "paper",
              seed: int | None = None, work: Path | None = None) -> dict[str, Any] | None:
    row = next((r for r in res["rows"] if r["id"] == row_id), None)
    if row is None or regime not in row["regimes"]:
        return None
    runs = row["regimes"][regime]["runs"]
    if not runs:
        return None
    run = next((r for r in runs if r["seed"] == seed), runs[0]) if seed is not None else runs[0]
    return _load(run.get("track_file"), work)


def draw_figures(res: dict[str, Any], out_dir: str | Path, work: Path | None = None) -> list[str]:
    """Figs. 1–5 of the paper from the saved tracks (seed 1 / the MAGSAT recording) under the work
    directory ``work`` (default :func:`~hil.paper.rows.default_work`); returns the PNGs."""
    import matplotlib

    matplotlib.use("Agg")

    out = Path(out_dir)
    work = default_work() if work is None else Path(work)
    made = [_fig1(res, out, work), _fig2(res, out, work), _fig3(res, out, work), _fig4(res, out, work),
            _fig5(res, out, work)]
    return [p for p in made if p is not None]


def _save(fig: Any, path: Path) -> str:
    """Lay ``fig`` out, write it to ``path`` (120 dpi) and close it."""
    import matplotlib.pyplot as plt

    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)
    return str(path)


def _finish(fig: Any, ax: Any, path: Path, log: bool = True) -> str:
    """The time axis (0–48 h), the grid and the legend of ``ax``, then :func:`_save`."""
    if log:
        ax.set_yscale("log")
    ax.set_xlabel("time (h)")
    ax.set_xlim(0, 48)
    ax.grid(True, which="both", lw=0.3, color="0.85")
    ax.legend(fontsize=8, loc="upper right", frameon=False)
    return _save(fig, path)


def _fig1(res: dict[str, Any], out: Path, work: Path) -> str | None:
    """Fig. 1: Cases A–E at 400 km."""
    import matplotlib.pyplot as plt

    tracks = {c["case"]: _load(c.get("track_file"), work) for c in res.get("fig1_cases", [])}
    tracks["E"] = _track_of(res, "table2-400km", work=work)
    if not any(v is not None for v in tracks.values()):
        return None
    fig, ax = plt.subplots(figsize=(7, 4.2))
    for (case, tr), (col, ls) in zip(sorted(tracks.items()), STYLES, strict=False):
        if tr is not None:
            ax.plot(tr["t_h"], tr["rss_km"], color=col, ls=ls, lw=1.0, label=f"Case {case}")
    if tracks["E"] is not None:
        te = tracks["E"]
        ax.plot(te["t_h"], te["sigma_pos_km"], color="k", lw=0.4, label="σ_pos (Case E)")
    ax.set_ylabel("RSS position error (km)")
    ax.set_title("Fig. 1: Cases A–E, 400 km, i 98.3° (paper regime, seed 1)", fontsize=9)
    return _finish(fig, ax, out / "fig1_cases_400km.png")


def _fig2(res: dict[str, Any], out: Path, work: Path) -> str | None:
    """Fig. 2: the inclinations of Table 3 (thin: σ_pos)."""
    import matplotlib.pyplot as plt

    inc = [(i, _track_of(res, f"table3-i{i}", work=work)) for i in (0, 30, 60, 90)]
    if not any(t is not None for _, t in inc):
        return None
    fig, ax = plt.subplots(figsize=(7, 4.2))
    for (i, tr), (col, ls) in zip(inc, STYLES, strict=False):
        if tr is not None:
            ax.plot(tr["t_h"], tr["rss_km"], color=col, ls=ls, lw=1.0, label=f"i = {i}°")
            ax.plot(tr["t_h"], tr["sigma_pos_km"], color=col, ls=ls, lw=0.35)
    ax.set_ylabel("RSS position error (km)")
    ax.set_title("Fig. 2: 400 km, e = 0 (thin: σ_pos; paper regime, seed 1)", fontsize=9)
    return _finish(fig, ax, out / "fig2_inclinations.png")


def _fig3(res: dict[str, Any], out: Path, work: Path) -> str | None:
    """Fig. 3: with and without bias estimation (above), the estimated x bias, nT (below)."""
    import matplotlib.pyplot as plt

    no = _track_of(res, "table4-bias50-noest", work=work)
    yes = _track_of(res, "table4-bias50-est", work=work)
    if no is None and yes is None:
        return None
    fig, (ax, ax2) = plt.subplots(2, 1, figsize=(7, 5.6), sharex=True,
                                  gridspec_kw={"height_ratios": [2, 1]})
    if no is not None:
        ax.plot(no["t_h"], no["rss_km"], color="k", ls="-", lw=1.0, label="without bias estimation")
    if yes is not None:
        ax.plot(yes["t_h"], yes["rss_km"], color="0.45", ls="--", lw=1.0, label="with bias estimation")
        ax.plot(yes["t_h"], yes["sigma_pos_km"], color="0.45", lw=0.4, label="σ_pos (with)")
        if yes["bias_nT"].size:
            ax2.plot(yes["t_h"], yes["bias_nT"][:, 0], color="k", lw=1.0, label="estimated x bias")
            ax2.axhline(50.0, color="0.5", ls=":", lw=1.0, label="true bias 50 nT")
    ax.set_yscale("log")
    ax.set_ylabel("RSS position error (km)")
    ax.grid(True, which="both", lw=0.3, color="0.85")
    ax.legend(fontsize=8, frameon=False)
    ax.set_title("Fig. 3: 50 nT x-axis bias + 20 nT noise, 600 km (paper regime, seed 1)", fontsize=9)
    ax2.set_ylabel("bias (nT)")
    return _finish(fig, ax2, out / "fig3_bias.png", log=False)


def _fig4(res: dict[str, Any], out: Path, work: Path) -> str | None:
    """Fig. 4: radial / along / cross-track errors at 40 s, EKF and UKF, i = 0° and 98.3°."""
    import matplotlib.pyplot as plt

    panels = [("table5-ekf-40s-equatorial", "EKF, i = 0°"), ("table5-ukf-40s-equatorial", "UKF, i = 0°"),
              ("table5-ekf-40s", "EKF, i = 98.3°"), ("table5-ukf-40s", "UKF, i = 98.3°")]
    trs = [(_track_of(res, rid, work=work), lab) for rid, lab in panels]
    if not any(t is not None for t, _ in trs):
        return None
    fig, axes = plt.subplots(2, 2, figsize=(9, 6), sharex=True)
    for ax, (tr, lab) in zip(axes.ravel(), trs, strict=True):
        if tr is not None:
            comps = (("-", "radial"), (":", "along-track"), ("--", "cross-track"))
            for k, (ls, name) in enumerate(comps):
                ax.plot(tr["t_h"], tr["rsw_km"][:, k], color="k", ls=ls, lw=0.9, label=name)
        ax.set_title(lab, fontsize=9)
        ax.set_ylim(-6, 6)
        ax.set_xlim(0, 48)
        ax.grid(True, lw=0.3, color="0.85")
        ax.set_ylabel("error (km)")
    axes[0, 0].legend(fontsize=7, frameon=False, loc="upper right")
    for ax in axes[1]:
        ax.set_xlabel("time (h)")
    fig.suptitle("Fig. 4: radial / along / cross-track errors at 40 s (paper regime, seed 1)",
                 fontsize=10)
    return _save(fig, out / "fig4_rac_40s.png")


def _fig5(res: dict[str, Any], out: Path, work: Path) -> str | None:
    """Fig. 5: the MAGSAT-like recording, EKF and UKF at 12 s and 60 s."""
    import matplotlib.pyplot as plt

    mg = [(rid, _track_of(res, rid, "realistic", MAGSAT_RECORDING_SEED, work=work)) for rid in
          ("magsat-ekf-12s", "magsat-ukf-12s", "magsat-ekf-60s", "magsat-ukf-60s")]
    if not any(t is not None for _, t in mg):
        return None
    fig, ax = plt.subplots(figsize=(7, 4.2))
    look = {"magsat-ekf-12s": ("0.55", "-"), "magsat-ukf-12s": ("0.55", "--"),
            "magsat-ekf-60s": ("k", "-"), "magsat-ukf-60s": ("k", "--")}
    for rid, tr in mg:
        if tr is not None:
            col, ls = look[rid]
            lab = rid.replace("magsat-", "").replace("-", " ").upper()
            ax.plot(tr["t_h"], tr["rss_km"], color=col, ls=ls, lw=1.0, label=lab)
    ukf = dict(mg)["magsat-ukf-12s"]
    if ukf is not None:
        ax.plot(ukf["t_h"], ukf["sigma_pos_km"], color="0.55", lw=0.4, label="σ_pos (UKF 12 S)")
    ax.axhline(5.0, color="0.7", lw=0.6, ls=":")
    ax.set_ylabel("RSS position error (km)")
    ax.set_title("Fig. 5: MAGSAT-like recording, IGRF3 filter (gray 12 s, black 60 s; dashed UKF)",
                 fontsize=9)
    return _finish(fig, ax, out / "fig5_magsat.png")
