"""``results.md``: the tables of a ``results.json`` object (:func:`~hil.paper.results.build_results`) in
Markdown, as ``hil paper`` writes and prints them.

One function per section: each regime's table of the rows, Table 5's radial/along/cross maxima, the
paper's own windows, the literal tuning, the information bound, MAGSAT, the smoother, Fig. 1's cases,
the timing, the errors and the figures.  Distances in km, times in h.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

from hil.paper.results import is_finite
from hil.paper.rows import BOUND_OVERRIDES, MAGSAT_RECORDING_SEED

__all__ = ["format_overrides", "render_markdown"]

#: The regimes' tables, in report order: regime → title.
REGIME_TITLES = (("paper", "Paper regime (filter IGRF9 vs truth IGRF10)"),
                 ("realistic", "Realistic regime (filter IGRF8 vs truth IGRF10)"),
                 ("consider", "Realistic regime with consider parameters (filter IGRF8 + Schmidt "
                              "consider on the degree-1–2 Gauss coefficients, σ 3 nT)"))


def format_overrides(overrides: dict[str, Any]) -> str:
    """``{"kappa": "3-L", "process_noise_acc_m_s2": 1e-05}`` → ``"kappa 3-L, process_noise_acc_m_s2 1e-05"``
    (numbers in ``%g``, ``None`` as "unset", anything else as written)."""
    return ", ".join(f"{k} {v:g}" if isinstance(v, (int, float)) and not isinstance(v, bool)
                     else f"{k} unset" if v is None else f"{k} {v}" for k, v in overrides.items())


def _f(x: Any, spec: str = ".2f") -> str:
    return "–" if not is_finite(x) else format(float(x), spec)


def _ms(s: dict[str, Any], spec: str = ".2f") -> str:
    """``mean [min–max]`` of a :func:`~hil.paper.results.spread` dict."""
    if not s or s.get("mean") is None:
        return "–"
    if s["n"] == 1:
        return _f(s["mean"], spec)
    return f"{_f(s['mean'], spec)} [{_f(s['min'], spec)}–{_f(s['max'], spec)}]"


def _cov(a: dict[str, Any]) -> str:
    return "/".join(_f(a[k]["mean"], ".2f") for k in ("coverage_radial", "coverage_along", "coverage_cross"))


def _paper(row: dict[str, Any]) -> str:
    p = row["paper"]
    if p["avg_km"] is None:
        return f"max ≈ {_f(p['max_km'])}" if p["max_km"] is not None else "(worse than UKF)"
    return f"{_f(p['avg_km'])} ({_f(p['max_km'])})"


def _head(title: str, columns: Sequence[str], *paragraphs: str) -> list[str]:
    """A section's heading, its paragraphs (each followed by a blank line) and a table's header row."""
    return [f"## {title}", "", *(x for p in paragraphs for x in (p, "")),
            "| " + " | ".join(columns) + " |", "|" + "---|" * len(columns)]


def _table(items: Sequence[Any], head: list[str], line: Callable[[Any], str]) -> list[str]:
    """``head``, one line per item and a blank line; nothing when there are no items."""
    return [*head, *(line(x) for x in items), ""] if items else []


def render_markdown(res: dict[str, Any]) -> str:
    """The tables of ``results.md`` (also printed by ``hil paper``)."""
    L = _header(res)
    for regime, title in REGIME_TITLES:
        L += _regime_table(res, regime, title)
    for section in (_table5, _paper_window_table, _literal_table, _bound_table, _magsat_table,
                    _smoother_table, _fig1_table, _timing, _errors):
        L += section(res)
    figs = res.get("figures") or []
    L += _table(figs, ["## Figures", ""], lambda f: f"![{Path(f).stem}]({Path(f).name})")
    return "\n".join(L)


def _header(res: dict[str, Any]) -> list[str]:
    """Title, provenance, what the columns mean, the verdict counts."""
    st = res["settings"]
    return [
        "# `hil paper`: Roh, Park & Choi (2007) reproduced",
        "",
        f"commit `{res.get('git_commit')}` · {res['created_utc']} · {res['machine'].get('cpu')} "
        f"({res['machine'].get('cpu_count')} cores) · seeds {st['seeds']} · wall "
        f"{res['timing']['wall_s'] / 60.0:.1f} min with {res['timing']['jobs']} jobs"
        + (" · **--quick (short arcs: not comparable with the paper)**" if st["quick"] else ""),
        "",
        f"Window {st['window_h'][0]:g}–{st['window_h'][1]:g} h (MAGSAT maxima: "
        f"{st['magsat_window_h'][0]:g}–{st['magsat_window_h'][1]:g} h). avg = mean RSS position error, max = "
        "maximum RSS, km; ours = mean over seeds [min–max]; ratio = ours/paper; σ_pos = the filter's own "
        "mean √trace P_rr; 3σ cov = fraction of samples with |error| ≤ 3σ (radial/along/cross); NIS ok = "
        "seeds whose mean NIS lies in its 95 % interval. Verdict (paper regime, UKF): avg ≤ "
        f"{st['criteria']['avg_factor']:g}× and max ≤ {st['criteria']['max_factor']:g}× paper; bias row: "
        f"no-estimation ≥ {st['criteria']['bias_factor']:g}× with-estimation; EKF: info.",
        "",
        f"Verdicts: {', '.join(f'{k} {v}' for k, v in sorted(res['verdict_counts'].items()))}.",
        "",
    ]


def _regime_table(res: dict[str, Any], regime: str, title: str) -> list[str]:
    """The rows of Tables 2–5 in one regime (with the verdicts in the paper regime)."""
    rows = [r for r in res["rows"] if regime in r["regimes"] and r["table"] != "magsat"]
    columns = ["row", "paper avg (max)", "ours avg", "ours max", "ratio avg / max", "σ_pos", "3σ cov R/A/C",
               "NIS ok"] + (["verdict"] if regime == "paper" else [])

    def line(r: dict[str, Any]) -> str:
        a = r["regimes"][regime]
        out = (f"| {r['id']} ({r['label']}) | {_paper(r)} | {_ms(a['avg_km'])} | {_ms(a['max_km'])} | "
               f"{_f(a['ratio_avg'])} / {_f(a['ratio_max'])} | {_ms(a['sigma_pos_km'])} | {_cov(a)} | "
               f"{a['nis_consistent']} |")
        if regime == "paper":
            v = r["verdict"]
            out += f" **{v['status']}**: {v['reason']} |"
        return out

    return _table(rows, _head(title, columns), line)


def _table5(res: dict[str, Any]) -> list[str]:
    """Table 5's maximum radial / along / cross errors in every regime."""

    def line(r: dict[str, Any]) -> str:
        pr = r["paper"]["rac_max_km"]
        cells = []
        for regime in ("paper", "realistic", "consider"):
            a = r["regimes"].get(regime)
            keys = ("radial_max_km", "along_max_km", "cross_max_km")
            cells.append("–" if a is None else "/".join(_f(a[k]["mean"]) for k in keys))
        prs = "/".join(_f(x) for x in pr) if pr else "–"
        return f"| {r['id']} | {prs} | {cells[0]} | {cells[1]} | {cells[2]} |"

    return _table([r for r in res["rows"] if r["table"] == "table5"],
                  _head("Table 5: max radial / along / cross, km (mean over seeds)",
                        ["row", "paper R/A/C", "ours paper regime", "ours realistic", "ours consider"]), line)


def _paper_window_table(res: dict[str, Any]) -> list[str]:
    """The rows whose paper used another window, in that window."""

    def line(r: dict[str, Any]) -> str:
        a = r["regimes"]["paper"]["paper_window"]
        b = r["regimes"].get("realistic", {}).get("paper_window") or {}
        w = r["paper"]["window_h"]
        return (f"| {r['id']} | {w[0]:g}–{w[1]:g} | {_paper(r)} | {_ms(a['avg_km'])} | "
                f"{_ms(a['max_km'])} | "
                f"{_ms(b.get('avg_km', {}))} | {_ms(b.get('max_km', {}))} |")

    pw = [r for r in res["rows"] if r["paper"]["window_h"] and "paper" in r["regimes"]
          and "paper_window" in r["regimes"]["paper"]]
    return _table(pw, _head("In the paper's own window (reported, not judged)",
                            ["row", "window h", "paper avg (max)", "ours avg", "ours max", "realistic avg",
                             "realistic max"]), line)


def _literal_table(res: dict[str, Any]) -> list[str]:
    """Tables 2–5 (the UKF rows of Table 5) with the paper's literal tuning beside the scenario files'."""

    def line(r: dict[str, Any]) -> str:
        a = r["literal"]
        b = r["regimes"]["paper"]
        ov = format_overrides(a["overrides"])
        return (f"| {r['id']} | {_paper(r)} | {ov} | {_ms(a['avg_km'])} | {_ms(a['max_km'])} | "
                f"{_ms(a['sigma_pos_km'])} | {_cov(a)} | {_f(b['avg_km']['mean'])} / "
                f"{_f(b['max_km']['mean'])} |")

    lit = [r for r in res["rows"] if r.get("literal") and "paper" in r["regimes"]]
    return _table(lit, _head(
        "Tables 2–5 with the paper's literal tuning (paper regime; reported, not judged)",
        ["row", "paper avg (max)", "literal: overrides", "literal avg", "literal max", "σ_pos",
         "3σ cov R/A/C", "ours (scenario file) avg / max"],
        "The scenario files name only the filter, the field model, the initial error and the noise; "
        "every tuning key is derived from the models (σ_w per RSW axis from the gravity Case E leaves "
        "out, P0 from the initial error, κ = 0, batch acquisition, the field model's error states). "
        "Tables 2 and 4 keep the paper's start, P0 = 100 km / 100 m/s without acquisition. These runs "
        "put the paper's own tuning back on the same recordings: §III's P0, isotropic σ_w 1e-5 m/s² "
        "and κ = 3 − L for Tables 2–4, the Table 5 tuning (P0 3 km / 3 m/s, B*0 0.01, σ_w 1e-4 m/s², "
        "κ = 3 − L, no gate) for the UKF rows of Table 5."), line)


def _bound_table(res: dict[str, Any]) -> list[str]:
    """The information bound of each judged UKF row beside the paper's average and ours."""

    def line(r: dict[str, Any]) -> str:
        a = r["bound"]
        b = r["regimes"]["paper"]
        sb = a["sigma_pos_km"]["mean"]
        pr = r["paper"]["avg_km"]
        ok = is_finite(sb) and sb > 0.0
        return (f"| {r['id']} | {_paper(r)} | {_f(b['avg_km']['mean'])} | "
                f"{_f(b['sigma_pos_km']['mean'])} | {_ms(a['sigma_pos_km'])} | "
                f"{_f(pr / sb if ok and pr is not None else None)} | "
                f"{_f(b['avg_km']['mean'] / sb if ok and is_finite(b['avg_km']['mean']) else None)} | "
                f"{_ms(a['avg_km'])} |")

    bd = [r for r in res["rows"] if r.get("bound") and "paper" in r["regimes"]]
    return _table(bd, _head(
        "Information bound (paper regime; reported, not judged)",
        ["row", "paper avg (max)", "ours avg", "ours σ_pos", "bound σ_pos", "paper avg / bound",
         "ours avg / bound", "bound run avg"],
        "The same filter, recording and P0 with no process noise ("
        + format_overrides(dict(BOUND_OVERRIDES)) + "): its σ_pos is then the linearised Bayesian "
        "Cramér–Rao bound of the row, i.e. what these |B| samples can give with perfect dynamics, "
        "for any estimator.  An unbiased estimator at the bound has a mean RSS of about 0.8–0.9 × "
        "σ_pos (0.8 when one axis dominates).  Its own avg shows what dropping the process noise "
        "costs against a truth the filter's dynamics do not match."), line)


def _magsat_table(res: dict[str, Any]) -> list[str]:
    """The MAGSAT rows: acquisition time, maxima over 24–36 h (the recording; the seeds), verdicts."""

    def line(r: dict[str, Any]) -> str:
        a = r["regimes"]["realistic"]
        rec = a.get("recording") or {}
        t5 = a["time_to_5km_h"]
        t5s = "" if t5["n"] == len(a["seeds"]) else f" ({t5['n_failed']} never)"
        pre = "t<5 km ≤ 12 h; " if r["filter"] == "ukf" and "12" in r["id"] else ""
        return (f"| {r['id']} | {pre}{_paper(r)} | {_f(rec.get('time_to_5km_h'), '.1f')}; "
                f"{_ms(t5, '.1f')}{t5s} | {_ms(a.get('first_below_5km_h') or {}, '.1f')} | "
                f"{_f(rec.get('rss_max_km'))}; {_ms(a['max_km'])} | {_ms(a['w20_48']['avg_km'])} | "
                f"{_ms(a['sigma_pos_km'])} | {_cov(a)} | **{r['verdict']['status']}**: "
                f"{r['verdict']['reason']} |")

    mg = [r for r in res["rows"] if r["table"] == "magsat" and r["regimes"]]
    st = res["settings"]
    return _table(mg, _head(
        "MAGSAT-like recording (realistic by construction: filter IGRF3 vs DGRF1980 + crustal + "
        "external + jumps; ~1000 km / 1 km/s initial error)",
        ["row", "paper", "< 5 km for good from, h (recording; seeds)", "first < 5 km, h (seeds)",
         "max 24–36 h (recording; seeds)", "avg 20–48 h", "σ_pos 24–36 h", "3σ cov R/A/C", "verdict"],
        f"Seeds {st['magsat_seeds']} ({MAGSAT_RECORDING_SEED} = the shipped recording, Fig. 5)."), line)


def _smoother_table(res: dict[str, Any]) -> list[str]:
    """The unscented RTS smoother against the filter on Table 2 at 600 km."""
    sm = res.get("smoother")
    if not sm:
        return []
    return [*_head("Unscented RTS smoother (table2-600km, paper regime)",
                   ["filter avg", "smoother avg", "smoother max", "smoother/filter", "σ ratio", "target",
                    "status"],
                   "σ ratio = the smoother's mean √trace P_rr over the filter's (their own covariances).  "
                   "For a filter whose error matches its σ, the smoothed covariance combines the forward "
                   "filter's with the backward prediction's, which is no smaller; in a steady state that "
                   "bounds the σ ratio near 1/√2 ≈ 0.71, so an error ratio far below it needs a filter that "
                   "is worse than its own σ says."),
            f"| {_ms(sm['filter_avg_km'], '.3f')} | {_ms(sm['smoother_avg_km'], '.3f')} | "
            f"{_ms(sm['smoother_max_km'], '.3f')} | {_ms(sm['ratio'])} | "
            f"{_ms(sm.get('sigma_ratio') or {})} | ≤ {sm['target_ratio']:g} | **{sm['status']}** |", ""]


def _fig1_table(res: dict[str, Any]) -> list[str]:
    """Table 2 at 400 km with Fig. 1's Cases A–D, and Case E (the row itself, its first seed)."""
    cases = res.get("fig1_cases")
    if not cases:
        return []
    L = _head(f"Table 2 at 400 km, other dynamic models (Fig. 1; seed {cases[0]['seed']}, paper regime)",
              ["case", "paper avg (max)", "ours avg (max)", "σ_pos"])
    L += [f"| {c['case']} | {_f(c['paper_avg_km'])} ({_f(c['paper_max_km'])}) | {_f(c['avg_km'])} "
          f"({_f(c['max_km'])}) | {_f(c['sigma_pos_km'])} |" for c in cases]
    e_row = next((r for r in res["rows"] if r["id"] == "table2-400km" and "paper" in r["regimes"]), None)
    if e_row is not None:
        s0 = e_row["regimes"]["paper"]["runs"][0]
        s = (s0.get("stats") or {}).get("main") or {}
        L.append(f"| E | 0.71 (1.79) | {_f(s.get('rss_mean_km'))} ({_f(s.get('rss_max_km'))}) | "
                 f"{_f(s.get('sigma_pos_mean_km'))} |")
    return L + [""]


def _timing(res: dict[str, Any]) -> list[str]:
    """How many runs, and their wall and CPU-serial times, s."""
    tm = res["timing"]
    return ["## Timing", "",
            f"{tm['n_runs']} runs, wall {tm['wall_s']:.0f} s with {tm['jobs']} jobs; recordings generated in "
            f"{tm['generate_s_total']:.0f} s, estimates {tm['run_s_total']:.0f} s (CPU-serial sums).", ""]


def _errors(res: dict[str, Any]) -> list[str]:
    """Every failed run's and job's error."""
    errs = [e for r in res["rows"] for a in r["regimes"].values() for e in a.get("errors", [])]
    errs += res.get("job_errors", [])
    return _table(errs, ["## Errors", ""], lambda e: f"- {e}")
