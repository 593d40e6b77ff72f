"""``hil review RUN.mcap``: error statistics of a run, over a time window (default 20–48 h, the paper's
window: docs/paper/README.md).

    hil review RUN.mcap [--json] [--window-h A B] [--plot F.png | --plot DIR]

Reads ``/estimate/error`` (or, when a recording has none, recomputes the errors from
``/estimate/state`` and ``/truth/state``), ``/estimate/residual`` and ``/health`` of an MCAP — also
of a file whose writer was killed (:func:`hil.io.mcap_sink.read_mcap`).  Hours are filter time since
the scenario epoch (``t_s / 3600``).  The window is clipped to the data; when the clipped window is
empty the whole arc is used; either way ``window_note`` says so.

Statistics (:func:`review_stats`; every ``*_km`` is km; R/A/C = radial, along-track, cross-track in the
truth's RSW frame)::

    =========================== ===================================================================
    ``rss_mean_km``, ``rss_rms_km``, ``rss_max_km``   RSS position error in the window
    ``radial_max_km`` …         max |component| in the window (``radial_rms_km`` … too)
    ``window_h``                the window used ``[a, b]`` (``window_requested_h``, ``data_h`` beside it)
    ``n_updates``               filter updates over the whole run (accepted + gated out)
    ``n_rejected``              updates the NIS gate rejected (input rejects: ``n_input_rejects``)
    ``nis_mean``                mean NIS of the accepted updates in the window; ``nis_dof`` = m
    ``nis_interval_95``         95 % interval of the mean of N χ²_m values:
                                [χ²_{Nm}(0.025), χ²_{Nm}(0.975)]/N; ``nis_consistent`` = the mean lies
                                inside it
    ``nees_mean``, ``nees_pos_mean``   mean NEES over (r, v) (χ²₆) and over r (χ²₃) in the window, with
                                ``nees_interval_95`` / ``nees_pos_interval_95`` the same way
    ``sigma_coverage_{radial,along,cross}``  fraction of window samples with |error| ≤ 3σ on that axis
                                (a consistent Gaussian filter: 0.997)
    ``time_to_5km_h``           first time after which the RSS stays below 5 km (None if it ends above)
    ``first_below_5km_h``       first time the RSS is below 5 km at all (None if never)
    ``acquisition_exit_h``      when the filter left acquisition mode (None: never in it / never left)
    ``smooth_rss_mean_km``, ``smooth_rss_max_km``   the RTS smoother's RSS in the window, when the run
                                has ``/smooth/error`` (``hil estimate RUN.mcap --smooth``); else None
    ``mode_counts``             states per mode (acquiring, tracking, lost, reacquiring) over the run
    ``n_lost``                  losses of lock the monitor declared (incl. physically impossible states)
    =========================== ===================================================================

``--plot F.png`` draws RSS and R/A/C with ±3σ over the whole arc, the window shaded (matplotlib, Agg);
``--plot DIR`` writes every figure of :func:`plot_review` into DIR (errors, residuals, state, ground
track) and lists them as ``file://`` links (``--json``: ``figures``, name → path).
"""

from __future__ import annotations

import argparse
import json
import math
from pathlib import Path
from typing import Any

from hil.errors import ConfigError, DataError
from hil.pipeline.sink import Sink

__all__ = ["DEFAULT_WINDOW_H", "REVIEW_TOPICS", "ErrorTrack", "ReviewSink", "error_track", "review_stats",
           "stats_of_topics", "time_below_h", "plot_errors", "plot_review", "register", "run"]

#: The default statistics window, h (the paper's, docs/paper/README.md).
DEFAULT_WINDOW_H = (20.0, 48.0)
#: RSS below which the filter counts as acquired (``time_to_5km_h``), km.
ACQUIRED_KM = 5.0


class ErrorTrack:
    """Error time series of a run: ``t_h`` (N,), ``rss_km`` (N,), ``rsw_km`` (N, 3), ``sig3_km`` (N, 3),
    ``nees`` (N,), ``nees_pos`` (N,), and where it came from (``source``)."""

    def __init__(self, t_h: Any, rss_km: Any, rsw_km: Any, sig3_km: Any, nees: Any, nees_pos: Any,
                 source: str) -> None:
        import numpy as np

        self.t_h = np.asarray(t_h, dtype=float)
        self.rss_km = np.asarray(rss_km, dtype=float)
        self.rsw_km = np.asarray(rsw_km, dtype=float).reshape(-1, 3)
        self.sig3_km = np.asarray(sig3_km, dtype=float).reshape(-1, 3)
        self.nees = np.asarray(nees, dtype=float)
        self.nees_pos = np.asarray(nees_pos, dtype=float)
        self.source = source

    def __len__(self) -> int:
        return int(self.t_h.size)


def _nan(x: Any) -> float:
    return math.nan if x is None else float(x)


def error_track(topics: dict[str, list[dict[str, Any]]]) -> ErrorTrack | None:
    """The error track from ``/estimate/error``, else recomputed from states and truth, else None."""
    import numpy as np

    err = topics.get("/estimate/error") or []
    if err:
        return ErrorTrack([m["t_s"] / 3600.0 for m in err], [m["rss_km"] for m in err],
                          [[m["radial_km"], m["along_km"], m["cross_km"]] for m in err],
                          [[_nan(m["sigma3_radial_km"]), _nan(m["sigma3_along_km"]),
                            _nan(m["sigma3_cross_km"])] for m in err],
                          [_nan(m["nees"]) for m in err], [_nan(m["nees_pos"]) for m in err],
                          "/estimate/error")
    states = topics.get("/estimate/state") or []
    truth = topics.get("/truth/state") or []
    if not states or not truth:
        return None
    from hil.physics.orbits import rsw_matrix

    by_t = {round(m["t_s"] * 1e6): m for m in truth}
    rows = [(s, by_t[round(s["t_s"] * 1e6)]) for s in states if round(s["t_s"] * 1e6) in by_t]
    if not rows:
        return None
    t_h = np.array([s["t_s"] for s, _ in rows]) / 3600.0
    r = np.array([s["r_j2000_m"] for s, _ in rows])
    v = np.array([s["v_j2000_m_s"] for s, _ in rows])
    rt = np.array([t["r_j2000_m"] for _, t in rows])
    vt = np.array([t["v_j2000_m_s"] for _, t in rows])
    P = np.array([np.asarray(s["covariance"], dtype=float).reshape(s["n"], s["n"])[:6, :6] for s, _ in rows])
    dr, dv = r - rt, v - vt
    M = rsw_matrix(rt, vt)
    rsw = np.einsum("kij,kj->ki", M, dr) / 1000.0
    Prr = P[:, :3, :3]
    Prsw = np.einsum("kij,kjl,kml->kim", M, Prr, M)
    sig3 = 3.0 * np.sqrt(np.clip(np.diagonal(Prsw, axis1=1, axis2=2), 0.0, None)) / 1000.0
    d6 = np.concatenate([dr, dv], axis=1)
    nees = np.einsum("ki,ki->k", d6, np.linalg.solve(P, d6[..., None])[..., 0])
    nees_pos = np.einsum("ki,ki->k", dr, np.linalg.solve(Prr, dr[..., None])[..., 0])
    return ErrorTrack(t_h, np.linalg.norm(dr, axis=1) / 1000.0, rsw, sig3, nees, nees_pos,
                      "/estimate/state vs /truth/state")


def time_below_h(t_h: Any, rss_km: Any, threshold_km: float) -> float | None:
    """First time after which ``rss_km`` stays below ``threshold_km``: the sample after the last one at or
    above it; the first time if none is; None if the last one is."""
    import numpy as np

    t = np.asarray(t_h, dtype=float)
    above = np.flatnonzero(np.asarray(rss_km, dtype=float) >= threshold_km)
    if above.size == 0:
        return float(t[0]) if t.size else None
    if above[-1] == t.size - 1:
        return None
    return float(t[above[-1] + 1])


def _chi2_mean_interval(n: int, dof: int, p: float = 0.95) -> list[float] | None:
    if n <= 0:
        return None
    from scipy.stats import chi2

    a = (1.0 - p) / 2.0
    return [float(chi2.ppf(a, n * dof) / n), float(chi2.ppf(1.0 - a, n * dof) / n)]


def _f(x: float) -> float | None:
    return float(x) if math.isfinite(x) else None


def _window(t_h: Any, window_h: tuple[float, float]) -> tuple[float, float, str | None]:
    lo_req, hi_req = float(window_h[0]), float(window_h[1])
    t0, t1 = float(t_h.min()), float(t_h.max())
    lo, hi = max(lo_req, t0), min(hi_req, t1)
    if lo > hi:
        return t0, t1, (f"the requested window {lo_req:g}–{hi_req:g} h lies outside the data "
                        f"({t0:.3f}–{t1:.3f} h): statistics over the whole arc")
    if lo != lo_req or hi != hi_req:
        return lo, hi, (f"the requested window {lo_req:g}–{hi_req:g} h was clipped to the data: "
                        f"{lo:.3f}–{hi:.3f} h")
    return lo, hi, None


#: The topics :func:`review_stats` reads (what :class:`ReviewSink` keeps).
REVIEW_TOPICS = ("/estimate/error", "/estimate/residual", "/health", "/mag/reject", "/smooth/error")


def review_stats(path: str | Path, window_h: tuple[float, float] = DEFAULT_WINDOW_H) -> dict[str, Any]:
    """Error and consistency statistics of an MCAP run (module docstring for every key)."""
    from hil.io.mcap_sink import read_mcap

    _check_window(window_h)
    p = Path(path)
    if not p.is_file():
        raise ConfigError(f"{p}: no such MCAP file")
    res = read_mcap(p, set(REVIEW_TOPICS))
    topics = res.topics
    if not topics.get("/estimate/error"):  # recompute from states and truth (decoding states is slow)
        topics.update(read_mcap(p, {"/estimate/state", "/truth/state"}).topics)
    return stats_of_topics(topics, window_h, file=str(p), finished=res.finished)


def _check_window(window_h: tuple[float, float]) -> None:
    if window_h[0] >= window_h[1]:
        raise ConfigError(f"--window-h {window_h[0]:g} {window_h[1]:g}: need A < B", key="window_h")


def stats_of_topics(topics: dict[str, list[dict[str, Any]]],
                    window_h: tuple[float, float] = DEFAULT_WINDOW_H, *, file: str | None = None,
                    finished: bool = True) -> dict[str, Any]:
    """:func:`review_stats` of a run's decoded messages by topic (those of :data:`REVIEW_TOPICS`, or
    ``/estimate/state`` and ``/truth/state`` instead of ``/estimate/error``), as read from its MCAP or
    kept by a :class:`ReviewSink`; ``file`` and ``finished`` are reported as given."""
    import numpy as np

    _check_window(window_h)
    resid = topics.get("/estimate/residual") or []
    states = topics.get("/estimate/state") or []
    if not resid and not states and not topics.get("/estimate/error"):
        raise DataError(f"{file or 'the run'}: no /estimate/residual or /estimate/state messages "
                        "(not a hil run?)")
    health = topics.get("/health") or []
    out: dict[str, Any] = {"file": file, "finished": finished}
    track = error_track(topics) if ("/estimate/error" in topics or "/truth/state" in topics) else None
    # time axis for the window: errors if any, else residuals
    t_axis = track.t_h if track is not None and len(track) else np.array([m["t_s"] / 3600.0 for m in resid])
    lo, hi, note = _window(t_axis, window_h)
    out.update({"window_h": [lo, hi], "window_requested_h": [float(window_h[0]), float(window_h[1])],
                "window_note": note, "data_h": [float(t_axis.min()), float(t_axis.max())]})
    out.update(_residual_stats(resid, topics.get("/mag/reject") or [], lo, hi))
    out["acquisition_exit_h"] = _acquisition_exit_h(health)
    out.update(_smoother_stats(topics.get("/smooth/error") or [], lo, hi))
    out.update(_mode_stats(health))
    out.update(_error_stats(track, lo, hi))
    return out


class ReviewSink(Sink):
    """A pipeline sink that keeps, in memory, the messages of :data:`REVIEW_TOPICS` exactly as a run's
    MCAP holds them (each record as its :mod:`hil.io.schemas` message's JSON values,
    :func:`~hil.io.schemas.json_values`), so that :func:`stats_of_topics` of :attr:`topics` equals
    :func:`review_stats` of that MCAP without writing or reading a file.  Put it among the sinks the
    truth sink feeds (:func:`hil.estimate.estimate` ``extra_sinks``)."""

    def __init__(self) -> None:
        self.topics: dict[str, list[dict[str, Any]]] = {}

    def _keep(self, topic: str, message: tuple[int, dict[str, Any]]) -> None:
        from hil.io.schemas import json_values

        self.topics.setdefault(topic, []).append(json_values(message[1]))

    def on_reject(self, rec: Any) -> None:
        from hil.io import schemas

        self._keep("/mag/reject", schemas.reject_message(rec))

    def on_residual(self, rec: Any) -> None:
        from hil.io import schemas

        self._keep("/estimate/residual", schemas.residual_message(rec))

    def on_error(self, rec: Any) -> None:
        from hil.io import schemas

        self._keep("/estimate/error", schemas.error_message(rec))

    def on_health(self, rec: Any) -> None:
        from hil.io import schemas

        self._keep("/health", schemas.health_message(rec))


def _count(items: list[str]) -> dict[str, int]:
    d: dict[str, int] = {}
    for k in items:
        d[k] = d.get(k, 0) + 1
    return d

def _residual_stats(resid: list[dict[str, Any]], rejects: list[dict[str, Any]], lo: float,
                    hi: float) -> dict[str, Any]:
    """Update counts, gate and input rejections, and the window's mean NIS with its 95 % interval."""
    import numpy as np

    acc = np.array([bool(m["accepted"]) for m in resid], dtype=bool)
    t_r = np.array([m["t_s"] / 3600.0 for m in resid])
    nis = np.array([_nan(m["nis"]) for m in resid])
    dof = int(resid[0]["dof"]) if resid else 0
    in_w = (t_r >= lo) & (t_r <= hi)
    sel = in_w & acc & np.isfinite(nis)
    nis_mean = float(nis[sel].mean()) if sel.any() else math.nan
    interval = _chi2_mean_interval(int(sel.sum()), dof) if dof else None
    return {
        "n_updates": len(resid), "n_accepted": int(acc.sum()), "n_rejected": int((~acc).sum()),
        "n_rejected_window": int((in_w & ~acc).sum()),
        "gate_reject_reasons": _count([m["reason"] for m in resid if not m["accepted"]]),
        "n_input_rejects": len(rejects),
        "input_reject_reasons": _count([m["reason"] for m in rejects]),
        "nis_mean": _f(nis_mean), "nis_dof": dof, "nis_n": int(sel.sum()), "nis_interval_95": interval,
        "nis_consistent": None if interval is None or not math.isfinite(nis_mean)
        else bool(interval[0] <= nis_mean <= interval[1]),
    }


def _acquisition_exit_h(health: list[dict[str, Any]]) -> float | None:
    """Time of the first mode transition a health record reports, h since the epoch."""
    for h in health:
        if h.get("transitions"):
            return float(h["transitions"][0]["t_s"]) / 3600.0
    return None


def _smoother_stats(sm: list[dict[str, Any]], lo: float, hi: float) -> dict[str, Any]:
    """The RTS smoother's track (``hil estimate RUN.mcap --smooth``) over the window."""
    import numpy as np

    t_sm = np.array([m["t_s"] / 3600.0 for m in sm])
    w_sm = (t_sm >= lo) & (t_sm <= hi) if sm else np.zeros(0, dtype=bool)
    rss_sm = np.array([m["rss_km"] for m in sm])[w_sm] if sm else np.zeros(0)
    return {"smooth_n_window": int(rss_sm.size),
            "smooth_rss_mean_km": float(rss_sm.mean()) if rss_sm.size else None,
            "smooth_rss_max_km": float(rss_sm.max()) if rss_sm.size else None}


def _mode_stats(health: list[dict[str, Any]]) -> dict[str, Any]:
    """States per mode (hil.estimation.lock) and the number of losses, from the last health record."""
    last = health[-1] if health else {}
    counters = last.get("counters") or {}
    return {"mode_counts": dict(last.get("mode_counts") or {}),
            "n_lost": int(counters.get("mode_lost", 0) + counters.get("mode_impossible_state", 0))}


_ERROR_KEYS_KM = ("rss_mean_km", "rss_rms_km", "rss_max_km", "radial_max_km", "along_max_km", "cross_max_km",
                  "radial_rms_km", "along_rms_km", "cross_rms_km")


def _error_stats(track: ErrorTrack | None, lo: float, hi: float) -> dict[str, Any]:
    """RSS and R/A/C errors, 3σ coverage and NEES over the window (all None without a truth)."""
    import numpy as np

    if track is None or not len(track):
        out: dict[str, Any] = dict.fromkeys(_ERROR_KEYS_KM)
        out.update({"n_window": 0, "time_to_5km_h": None, "first_below_5km_h": None, "error_source": None,
                    "final_rss_km": None,
                    "nees_mean": None, "nees_pos_mean": None, "nees_interval_95": None,
                    "nees_pos_interval_95": None, "sigma_coverage_radial": None, "sigma_coverage_along": None,
                    "sigma_coverage_cross": None})
        return out
    w = (track.t_h >= lo) & (track.t_h <= hi)
    rss = track.rss_km[w]
    e = np.abs(track.rsw_km[w])
    s3 = track.sig3_km[w]
    cover = (e <= s3)
    nees_w = track.nees[w][np.isfinite(track.nees[w])]
    neesp_w = track.nees_pos[w][np.isfinite(track.nees_pos[w])]
    t5 = time_below_h(track.t_h, track.rss_km, ACQUIRED_KM)
    below = np.flatnonzero(np.asarray(track.rss_km, dtype=float) < ACQUIRED_KM)
    return {
        "first_below_5km_h": float(track.t_h[below[0]]) if below.size else None,
        "error_source": track.source, "n_window": int(w.sum()),
        "rss_mean_km": float(rss.mean()), "rss_rms_km": float(np.sqrt(np.mean(rss**2))),
        "rss_max_km": float(rss.max()),
        "radial_max_km": float(e[:, 0].max()), "along_max_km": float(e[:, 1].max()),
        "cross_max_km": float(e[:, 2].max()),
        "radial_rms_km": float(np.sqrt(np.mean(e[:, 0] ** 2))),
        "along_rms_km": float(np.sqrt(np.mean(e[:, 1] ** 2))),
        "cross_rms_km": float(np.sqrt(np.mean(e[:, 2] ** 2))),
        "sigma_coverage_radial": float(cover[:, 0].mean()), "sigma_coverage_along": float(cover[:, 1].mean()),
        "sigma_coverage_cross": float(cover[:, 2].mean()),
        "nees_mean": _f(float(nees_w.mean())) if nees_w.size else None,
        "nees_pos_mean": _f(float(neesp_w.mean())) if neesp_w.size else None,
        "nees_interval_95": _chi2_mean_interval(int(nees_w.size), 6),
        "nees_pos_interval_95": _chi2_mean_interval(int(neesp_w.size), 3),
        "time_to_5km_h": t5, "final_rss_km": float(track.rss_km[-1]),
    }



def plot_errors(path: str | Path, out_png: str | Path,
                window_h: tuple[float, float] = DEFAULT_WINDOW_H) -> Path:
    """RSS and R/A/C errors with ±3σ over the arc, the statistics window shaded; returns the PNG path."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from hil.io.mcap_sink import read_mcap

    topics = read_mcap(path, {"/estimate/error"}).topics
    if not topics.get("/estimate/error"):
        topics = read_mcap(path, {"/estimate/state", "/truth/state"}).topics
    track = error_track(topics)
    if track is None or not len(track):
        raise DataError(f"{path}: no errors to plot (the run had no truth)")
    lo, hi, _ = _window(track.t_h, window_h)
    fig, axes = plt.subplots(4, 1, figsize=(9, 9), sharex=True)
    axes[0].plot(track.t_h, track.rss_km, "k-", lw=0.8)
    axes[0].set_ylabel("RSS (km)")
    for i, (ax, name) in enumerate(zip(axes[1:], ("radial", "along-track", "cross-track"), strict=True)):
        ax.plot(track.t_h, track.rsw_km[:, i], "C0-", lw=0.8, label="error")
        ax.plot(track.t_h, track.sig3_km[:, i], "C3-", lw=0.6, label="±3σ")
        ax.plot(track.t_h, -track.sig3_km[:, i], "C3-", lw=0.6)
        ax.set_ylabel(f"{name} (km)")
    axes[1].legend(loc="upper right", fontsize=8)
    for ax in axes:
        ax.axvspan(lo, hi, color="0.9", zorder=0)
    axes[-1].set_xlabel("time since epoch (h)")
    axes[0].set_title(f"{Path(path).name}: estimate − truth (window {lo:g}–{hi:g} h shaded)")
    return _save(fig, axes, Path(out_png))


def _save(fig: Any, axes: Any, path: Path) -> Path:
    """Grid on every axis, tight layout, write ``path`` at 110 dpi and close the figure."""
    import matplotlib.pyplot as plt

    for ax in axes:
        ax.grid(True, lw=0.3)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def _plot_residuals(resid: list[dict[str, Any]], path: Path) -> Path:
    """NIS (accepted, rejected) and the innovation components against time."""
    import matplotlib.pyplot as plt
    import numpy as np

    t = np.array([m["t_s"] for m in resid]) / 3600.0
    acc = np.array([bool(m["accepted"]) for m in resid])
    nis = np.array([_nan(m["nis"]) for m in resid])
    nu = np.array([[_nan(v) for v in m["innovation"]] for m in resid])
    fig, axes = plt.subplots(2, 1, figsize=(9, 6), sharex=True)
    axes[0].plot(t[acc], nis[acc], "C2.", ms=1.5, label="accepted")
    axes[0].plot(t[~acc], nis[~acc], "C3x", ms=4, label="rejected")
    axes[0].set_ylabel("NIS")
    axes[0].legend(loc="upper right", fontsize=8)
    for i in range(nu.shape[1]):
        axes[1].plot(t[acc], nu[acc, i], lw=0.6, label=f"ν_{'xyz'[i]}" if nu.shape[1] == 3 else f"ν_{i}")
    axes[1].set_ylabel("innovation (nT)")
    axes[1].legend(loc="upper right", fontsize=8)
    axes[1].set_xlabel("time since epoch (h)")
    return _save(fig, axes, path)


def _plot_state(states: list[dict[str, Any]], path: Path) -> Path:
    """σ position (acquisition shaded), B* and the bias states against time."""
    import matplotlib.pyplot as plt
    import numpy as np

    t = np.array([m["t_s"] for m in states]) / 3600.0
    fig, axes = plt.subplots(3, 1, figsize=(9, 7), sharex=True)
    axes[0].semilogy(t, [m["sigma_pos_m"] / 1000.0 for m in states], "C2-", lw=0.8)
    axes[0].set_ylabel("σ position (km)")
    acq = np.array([bool(m["acquisition"]) for m in states])
    if acq.any():
        axes[0].fill_between(t, 0, 1, where=acq, color="orange", alpha=0.2,
                             transform=axes[0].get_xaxis_transform(), label="acquiring")
        axes[0].legend(loc="upper right", fontsize=8)
    axes[1].plot(t, [_nan(m["bstar_m2_kg"]) for m in states], "C8-", lw=0.8)
    axes[1].set_ylabel("B* (m²/kg)")
    bias = np.array([m["bias_nT"] for m in states], dtype=float)
    for i in range(bias.shape[1] if bias.ndim == 2 else 0):
        axes[2].plot(t, bias[:, i], lw=0.8, label="xyz"[i] if bias.shape[1] == 3 else str(i))
    if bias.ndim == 2 and bias.shape[1]:
        axes[2].legend(loc="upper right", fontsize=8)
    else:
        axes[2].text(0.5, 0.5, "no bias in this filter's state", transform=axes[2].transAxes,
                     ha="center", va="center", color="0.4")
    axes[2].set_ylabel("bias (nT)")
    axes[2].set_xlabel("time since epoch (h)")
    return _save(fig, axes, path)


def _plot_ground_track(truth: list[dict[str, Any]], states: list[dict[str, Any]], path: Path) -> Path:
    """Sub-satellite points (geodetic latitude, longitude) of the truth and the estimate."""
    import matplotlib.pyplot as plt
    import numpy as np

    from hil.io.geo import subsatellite_points

    fig, ax = plt.subplots(figsize=(9, 4.8))
    for msgs, style, label in ((truth, "C2.", "truth"), (states, "C0.", "estimate")):
        if not msgs:
            continue
        tu = np.array([m["timestamp"]["sec"] + m["timestamp"]["nsec"] * 1e-9 for m in msgs])
        lat, lon, _ = subsatellite_points(tu, np.array([m["r_j2000_m"] for m in msgs]))
        ax.plot(lon, lat, style, ms=0.8 if label == "estimate" else 1.6, label=label)
    ax.set_xlim(-180, 180)
    ax.set_ylim(-90, 90)
    ax.set_xticks(range(-180, 181, 30))
    ax.set_yticks(range(-90, 91, 30))
    ax.set_xlabel("longitude (°)")
    ax.set_ylabel("latitude (°)")
    ax.set_title("ground track (sub-satellite points)")
    ax.legend(loc="upper right", fontsize=8, markerscale=6)
    return _save(fig, [ax], path)


def plot_review(path: str | Path, out_dir: str | Path,
                window_h: tuple[float, float] = DEFAULT_WINDOW_H) -> dict[str, Path]:
    """The review's figures as PNGs in ``out_dir``: ``errors.png`` (:func:`plot_errors`, when the run has
    a truth), ``residuals.png`` (NIS accepted/rejected, innovation), ``state.png`` (σ position, B*,
    biases, acquisition) and ``ground_track.png`` (sub-satellite points of the estimate and the truth).
    Returns name → path of the figures written."""
    import matplotlib

    matplotlib.use("Agg")

    from hil.io.mcap_sink import read_mcap

    out = Path(out_dir)
    try:
        out.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise ConfigError(f"--plot {out}: cannot create the directory: {exc}") from None
    topics = read_mcap(path, {"/estimate/residual", "/estimate/state", "/truth/state"}).topics
    figs: dict[str, Path] = {}
    try:
        figs["errors"] = plot_errors(path, out / "errors.png", window_h)
    except DataError:
        pass  # no truth: no error figure
    resid = topics.get("/estimate/residual") or []
    if resid:
        figs["residuals"] = _plot_residuals(resid, out / "residuals.png")
    states = topics.get("/estimate/state") or []
    if states:
        figs["state"] = _plot_state(states, out / "state.png")
        figs["ground_track"] = _plot_ground_track(topics.get("/truth/state") or [], states,
                                                  out / "ground_track.png")
    return figs


def register(subparsers: Any) -> None:
    """Add ``review`` to the ``hil`` command line."""
    p = subparsers.add_parser("review", help="error statistics of a run's MCAP", description=__doc__,
                              formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("mcap", type=Path, metavar="RUN.mcap")
    p.add_argument("--json", action="store_true", help="print one JSON object")
    p.add_argument("--window-h", nargs=2, type=float, metavar=("A", "B"), default=list(DEFAULT_WINDOW_H),
                   help="statistics window, hours since the epoch (default 20 48)")
    p.add_argument("--plot", type=Path, metavar="F.png|DIR",
                   help="F.png: a PNG of the errors with ±3σ; DIR: every review figure as a PNG in DIR")
    p.set_defaults(func=run)


def _fmt(x: Any, spec: str = ".3f") -> str:
    if x is None:
        return "–"
    if isinstance(x, float):
        return format(x, spec)
    return str(x)


def run(args: argparse.Namespace) -> int:
    """Entry point of ``hil review``."""
    window = (float(args.window_h[0]), float(args.window_h[1]))
    st = review_stats(args.mcap, window)
    if args.plot is not None:
        if args.plot.suffix.lower() == ".png":
            st["plot"] = str(plot_errors(args.mcap, args.plot, window))
        else:
            st["figures"] = {k: str(v) for k, v in plot_review(args.mcap, args.plot, window).items()}
    if args.json:
        from hil.io.jsonable import to_jsonable

        print(json.dumps(to_jsonable(st), allow_nan=False))
        return 0
    tail = "" if st["finished"] else "  (unfinished file: read up to its last chunk)"
    print(f"hil review: {st['file']}{tail}")
    a, b = st["window_h"]
    print(f"  window                 {a:.3f}–{b:.3f} h ({st['n_window']} error samples)")
    if st["window_note"]:
        print(f"  note                   {st['window_note']}")
    if st["rss_mean_km"] is None:
        print("  errors                 – (no truth in this run)")
    else:
        print(f"  RSS mean / rms / max   {st['rss_mean_km']:.3f} / {st['rss_rms_km']:.3f} / "
              f"{st['rss_max_km']:.3f} km")
        print(f"  max |R| |A| |C|        {st['radial_max_km']:.3f} {st['along_max_km']:.3f} "
              f"{st['cross_max_km']:.3f} km")
        print(f"  3σ coverage R A C      {st['sigma_coverage_radial']:.3f} {st['sigma_coverage_along']:.3f} "
              f"{st['sigma_coverage_cross']:.3f}")
        print(f"  NEES mean (r,v | r)    {_fmt(st['nees_mean'], '.2f')} | "
              f"{_fmt(st['nees_pos_mean'], '.2f')}  (consistent: 6 | 3)")
        print(f"  time to < 5 km         {_fmt(st['time_to_5km_h'])} h")
    if st["smooth_rss_mean_km"] is not None:
        print(f"  smoother RSS mean/max  {st['smooth_rss_mean_km']:.3f} / {st['smooth_rss_max_km']:.3f} km "
              f"({st['smooth_n_window']} samples; filter above)")
    iv = st["nis_interval_95"]
    ivs = "–" if iv is None else f"[{iv[0]:.3f}, {iv[1]:.3f}]"
    print(f"  NIS mean               {_fmt(st['nis_mean'])} (dof {st['nis_dof']}, 95 % interval {ivs}, "
          f"consistent: {_fmt(st['nis_consistent'])})")
    print(f"  updates                {st['n_updates']} ({st['n_rejected']} gated out); input rejects "
          f"{st['n_input_rejects']}")
    if st["acquisition_exit_h"] is not None:
        print(f"  acquisition left at    {st['acquisition_exit_h']:.3f} h")
    if st.get("mode_counts"):
        counts = ", ".join(f"{k} {v}" for k, v in sorted(st["mode_counts"].items()))
        print(f"  states by mode         {counts}; losses of lock {st['n_lost']}")
    if "plot" in st:
        print(f"  plot                   {st['plot']}")
    for name, fig in st.get("figures", {}).items():
        print(f"  figure {name:<15} {Path(fig).resolve().as_uri()}")
    return 0
