"""The study report: HTML and Markdown with, per measure, a MOS plot (conditions along x, MOS with CI, as in
the thesis's Fig. 5.7), an interaction plot, the ANOVA and t-test tables, normality results and screening; and
the SSQ scores. Plots are PNG files next to the pages (matplotlib, Agg backend).
"""

from __future__ import annotations

import dataclasses
import html
import json
from pathlib import Path

import numpy as np
import pandas as pd

from teleview.qoe.analysis import SSQ_SUBSCALES, MeasureAnalysis, StudyAnalysis, to_jsonable

COLOURS = ["#1f77b4", "#d62728", "#2ca02c", "#ff7f0e", "#9467bd", "#8c564b"]


def _plt():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def _ylabel(m: MeasureAnalysis, conf: float) -> str:
    what = "MOS" if m.kind == "rating" else "mean"
    unit = f" [{m.unit}]" if m.unit and m.unit != "count" else ""
    return f"{m.measure} {what}{unit} ({conf:.0%} CI)"


def plot_mos(
    m: MeasureAnalysis, factors: list[str], levels: dict[str, list[str]], path: Path, conf: float, pdf=None
):
    """Conditions along x (second factor's levels, grouped by the first factor's), MOS with CI error bars."""
    plt = _plt()
    fig, ax = plt.subplots(figsize=(7.0, 4.0), dpi=110)
    mos = m.mos
    if len(factors) >= 2:
        outer, inner = factors[0], factors[1]
        n_in = len(levels[inner])
        width = 0.8 / len(levels[outer])
        for j, lo in enumerate(levels[outer]):
            part = mos[mos[outer].astype(str) == lo].set_index(
                mos[mos[outer].astype(str) == lo][inner].astype(str)
            )
            part = part.reindex(levels[inner])
            x = np.arange(n_in) + (j - (len(levels[outer]) - 1) / 2) * width
            y = part["mos"].to_numpy(dtype=float)
            err = np.vstack(
                [y - part["ci_low"].to_numpy(dtype=float), part["ci_high"].to_numpy(dtype=float) - y]
            )
            ax.bar(x, y, width * 0.9, color=COLOURS[j % len(COLOURS)], alpha=0.75, label=f"{outer}={lo}")
            ax.errorbar(x, y, yerr=err, fmt="none", ecolor="black", capsize=4, lw=1.2)
        ax.set_xticks(np.arange(n_in), levels[inner])
        ax.set_xlabel(inner)
        ax.legend(loc="best", fontsize=8)
    else:
        f = factors[0]
        part = mos.set_index(mos[f].astype(str)).reindex(levels[f])
        x = np.arange(len(part))
        y = part["mos"].to_numpy(dtype=float)
        err = np.vstack([y - part["ci_low"].to_numpy(dtype=float), part["ci_high"].to_numpy(dtype=float) - y])
        ax.bar(x, y, 0.6, color=COLOURS[0], alpha=0.75)
        ax.errorbar(x, y, yerr=err, fmt="none", ecolor="black", capsize=4, lw=1.2)
        ax.set_xticks(x, levels[f])
        ax.set_xlabel(f)
    if m.spec is not None and m.spec.scale is not None:
        ax.set_ylim(m.spec.scale.low - 0.0, m.spec.scale.high + 0.3)
        ax.set_yticks(range(m.spec.scale.low, m.spec.scale.high + 1))
    ax.set_ylabel(_ylabel(m, conf))
    ax.set_title(f"{m.measure}: MOS per condition (n = {m.n_participants})")
    ax.grid(axis="y", alpha=0.3)
    fig.tight_layout()
    _save(fig, path, pdf)


def _save(fig, path: Path, pdf) -> None:
    fig.savefig(path)
    if pdf is not None:
        pdf.savefig(fig)
    _plt().close(fig)


def plot_interaction(
    m: MeasureAnalysis, factors: list[str], levels: dict[str, list[str]], path: Path, conf: float, pdf=None
):
    """Interaction plot: second factor along x, one line (with CI) per level of the first factor."""
    plt = _plt()
    fig, ax = plt.subplots(figsize=(6.0, 3.8), dpi=110)
    outer, inner = factors[0], factors[1]
    for j, lo in enumerate(levels[outer]):
        sel = m.mos[m.mos[outer].astype(str) == lo]
        part = sel.set_index(sel[inner].astype(str)).reindex(levels[inner])
        x = np.arange(len(levels[inner])) + (j - 0.5) * 0.05
        y = part["mos"].to_numpy(dtype=float)
        err = np.vstack([y - part["ci_low"].to_numpy(dtype=float), part["ci_high"].to_numpy(dtype=float) - y])
        ax.errorbar(
            x, y, yerr=err, marker="o", capsize=3, color=COLOURS[j % len(COLOURS)], label=f"{outer}={lo}"
        )
    ax.set_xticks(np.arange(len(levels[inner])), levels[inner])
    ax.set_xlabel(inner)
    ax.set_ylabel(_ylabel(m, conf))
    title = f"{m.measure}: {outer} x {inner}"
    if m.anova is not None and len(m.anova.effects) >= 3:
        e = m.anova.effects[2]
        title += f"\ninteraction F({e.df}, {e.df_error}) = {e.f:.2f}, p = {e.p:.3g}, p_GG = {e.p_gg:.3g}"
    ax.set_title(title, fontsize=9)
    ax.legend(fontsize=8)
    ax.grid(alpha=0.3)
    fig.tight_layout()
    _save(fig, path, pdf)


def plot_ssq(a: StudyAnalysis, path: Path, pdf=None):
    plt = _plt()
    s = a.ssq.summary
    phases = list(pd.unique(s["phase"]))
    fig, ax = plt.subplots(figsize=(6.0, 3.6), dpi=110)
    width = 0.8 / max(1, len(phases))
    for j, ph in enumerate(phases):
        part = s[s["phase"] == ph].set_index("subscale").reindex(list(SSQ_SUBSCALES))
        x = np.arange(len(SSQ_SUBSCALES)) + (j - (len(phases) - 1) / 2) * width
        y = part["mean"].to_numpy(dtype=float)
        err = np.vstack([y - part["ci_low"].to_numpy(dtype=float), part["ci_high"].to_numpy(dtype=float) - y])
        ax.bar(x, y, width * 0.9, color=COLOURS[j % len(COLOURS)], alpha=0.75, label=ph)
        ax.errorbar(x, y, yerr=err, fmt="none", ecolor="black", capsize=4)
    ax.set_xticks(np.arange(len(SSQ_SUBSCALES)), list(SSQ_SUBSCALES))
    ax.set_ylabel("SSQ score (Kennedy et al. 1993), 95% CI")
    ax.set_title("Simulator sickness by phase")
    ax.legend(fontsize=8)
    ax.grid(axis="y", alpha=0.3)
    fig.tight_layout()
    _save(fig, path, pdf)


def _fmt(v) -> str:
    if v is None or (isinstance(v, float) and not np.isfinite(v)) or v is pd.NA:
        return ""
    if isinstance(v, (bool, np.bool_)):
        return "yes" if v else "no"
    if isinstance(v, (float, np.floating)):
        return f"{v:.4g}" if abs(v) >= 1e-3 or v == 0 else f"{v:.2e}"
    return str(v)


def html_table(df: pd.DataFrame, cls: str = "") -> str:
    head = "".join(f"<th>{html.escape(str(c))}</th>" for c in df.columns)
    body = "".join(
        "<tr>" + "".join(f"<td>{html.escape(_fmt(v))}</td>" for v in row) + "</tr>"
        for row in df.itertuples(index=False)
    )
    return f'<table class="{cls}"><thead><tr>{head}</tr></thead><tbody>{body}</tbody></table>'


def md_table(df: pd.DataFrame) -> str:
    cols = [str(c) for c in df.columns]
    lines = ["| " + " | ".join(cols) + " |", "|" + "|".join("---" for _ in cols) + "|"]
    for row in df.itertuples(index=False):
        lines.append("| " + " | ".join(_fmt(v).replace("|", "\\|") for v in row) + " |")
    return "\n".join(lines)


def _anova_view(m: MeasureAnalysis) -> pd.DataFrame:
    t = m.anova.table()
    return t[
        [
            "source",
            "df",
            "df_error",
            "F",
            "p",
            "eps_GG",
            "p_GG",
            "eps_HF",
            "p_HF",
            "mauchly_W",
            "mauchly_p",
            "np2",
            "ng2",
        ]
    ]


def _pairwise_view(m: MeasureAnalysis) -> pd.DataFrame:
    p = m.pairwise
    if p.empty:
        return p
    v = p[
        [
            "contrast",
            "level",
            "A",
            "B",
            "mean_diff",
            "ci_low",
            "ci_high",
            "t",
            "dof",
            "p_unc",
            "p_adj",
            "d_z",
            "hedges_g",
        ]
    ].copy()
    v = v.rename(columns={"p_adj": "p_holm"})
    v["level"] = v["level"].where(v["level"].notna(), "")
    return v


CSS = """
body { font-family: system-ui, sans-serif; margin: 2em auto; max-width: 1100px; color: #222; }
table { border-collapse: collapse; margin: 0.6em 0 1.4em; font-size: 0.85em; }
th, td { border: 1px solid #ccc; padding: 0.25em 0.55em; text-align: right; }
th { background: #f0f0f0; } td:first-child, th:first-child { text-align: left; }
img { max-width: 100%; border: 1px solid #eee; } section { margin-bottom: 2.5em; }
.note { color: #666; font-size: 0.9em; }
"""


def _plot_view(m: MeasureAnalysis, factors: list[str], levels: dict[str, list[str]]):
    """With more than two factors the plots show the first factor against the combined others."""
    if len(factors) <= 2:
        return m.mos, factors, levels
    rest = factors[1:]
    mos = m.mos.copy()
    label = " / ".join(rest)
    mos[label] = mos[rest].astype(str).agg(" / ".join, axis=1)
    combos = [" / ".join(c) for c in pd.MultiIndex.from_product([levels[f] for f in rest])]
    return mos, [factors[0], label], {factors[0]: levels[factors[0]], label: combos}


def findings(m: MeasureAnalysis, alpha: float = 0.05) -> list[str]:
    """Plain sentences for the effects that are significant after the Greenhouse-Geisser correction, with the
    largest Holm-significant paired difference of each main effect."""
    out = []
    if m.anova is None:
        return out
    for e in m.anova.effects:
        if e.p_gg < alpha:
            s = (
                f"{e.source}: F({e.df}, {e.df_error}) = {e.f:.2f}, p_GG = {e.p_gg:.3g}, "
                f"partial eta^2 = {e.np2:.2f}"
            )
            if m.pairwise is not None and not m.pairwise.empty:
                pw = m.pairwise[(m.pairwise["contrast"] == e.source) & (m.pairwise["p_adj"] < alpha)]
                if not pw.empty:
                    r = pw.loc[pw["mean_diff"].abs().idxmax()]
                    s += (
                        f"; {r['A']} - {r['B']} = {r['mean_diff']:+.2f} "
                        f"[{r['ci_low']:.2f}, {r['ci_high']:.2f}] (p_Holm = {r['p_adj']:.3g})"
                    )
            out.append(s)
    return out


def write_report(
    a: StudyAnalysis, out_dir: str | Path, title: str | None = None, pdf: bool = False
) -> dict[str, Path]:
    """Write index.html, report.md, analysis.json and the PNG plots into ``out_dir`` (and report.pdf with every
    plot when ``pdf``); returns their paths."""
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    pdf_pages = None
    if pdf:
        _plt()
        from matplotlib.backends.backend_pdf import PdfPages

        pdf_pages = PdfPages(out / "report.pdf")
    try:
        return _write(a, out, title, pdf_pages)
    finally:
        if pdf_pages is not None:
            pdf_pages.close()


def _write(a: StudyAnalysis, out: Path, title: str | None, pdf) -> dict[str, Path]:
    title = title or a.name
    conf = a.confidence
    files: dict[str, Path] = {}
    if pdf is not None:
        files["pdf"] = out / "report.pdf"
    h = [
        f"<!doctype html><html><head><meta charset='utf-8'><title>{html.escape(title)}</title>"
        f"<style>{CSS}</style></head><body>",
        f"<h1>{html.escape(title)}</h1>",
    ]
    md = [f"# {title}", ""]
    summary = (
        f"{a.n_participants} participants; factors: "
        + "; ".join(f"{f} ({', '.join(a.levels[f])})" for f in a.factors)
        + f". MOS with {conf:.0%} t-based confidence intervals over participants' cell means; test trials "
        "only. Paired t-tests Holm-corrected within each family; repeated-measures ANOVA with Mauchly's test, "
        "Greenhouse-Geisser and Huynh-Feldt corrections; np2 partial and ng2 generalised eta squared. Beside "
        "MOS, ratings get the ITU-T P.913 subject model (maximum likelihood: each participant's bias and "
        "inconsistency, each condition's quality psi with its confidence interval). Missing observations: MOS "
        "per condition over the participants with a value there; ANOVA and paired t-tests over the participants "
        "with every condition; the subject model over every vote given. A task time whose target was not "
        "reached is censored at the attempt's time: the Kaplan-Meier table treats it so, MOS and ANOVA take "
        "that time (a lower bound)."
    )
    h.append(f"<p>{html.escape(summary)}</p>")
    md += [summary, ""]
    for m in a.measures:
        slug = "".join(c if c.isalnum() or c in "-_" else "_" for c in m.measure)
        h.append(f"<section id='{slug}'><h2>{html.escape(m.measure)}</h2>")
        md += [f"## {m.measure}", ""]
        if m.spec is not None and m.spec.question:
            h.append(f"<p class='note'>{html.escape(m.spec.question)}</p>")
        found = findings(m)
        if found:
            h.append("<ul class='findings'>" + "".join(f"<li>{html.escape(x)}</li>" for x in found) + "</ul>")
            md += [f"- {x}" for x in found] + [""]
        mos_png = out / f"mos_{slug}.png"
        pmos, pfactors, plevels = _plot_view(m, a.factors, a.levels)
        pm = dataclasses.replace(m, mos=pmos)
        plot_mos(pm, pfactors, plevels, mos_png, conf, pdf)
        files[f"mos_{slug}"] = mos_png
        h.append(f"<img class='plot' alt='MOS of {html.escape(m.measure)}' src='{mos_png.name}'>")
        md += [f"![MOS of {m.measure}]({mos_png.name})", ""]
        if len(a.factors) >= 2:
            ipng = out / f"interaction_{slug}.png"
            plot_interaction(pm, pfactors, plevels, ipng, conf, pdf)
            files[f"interaction_{slug}"] = ipng
            h.append(
                f"<img class='plot' alt='interaction plot of {html.escape(m.measure)}' src='{ipng.name}'>"
            )
            md += [f"![interaction of {m.measure}]({ipng.name})", ""]
        blocks = [("MOS per condition", m.mos), ("Shapiro-Wilk normality per cell", m.shapiro)]
        if m.anova is not None:
            blocks.append(("Repeated-measures ANOVA", _anova_view(m)))
        if not m.pairwise.empty:
            blocks.append(("Paired t-tests (Holm)", _pairwise_view(m)))
        if m.subject_quality is not None:
            blocks.append(
                (
                    f"Subject model (ITU-T P.913 maximum likelihood): quality psi per condition "
                    f"({conf:.0%} CI), |MOS - psi| at most {m.subject_model.max_mos_difference:.3f}",
                    m.subject_quality,
                )
            )
            blocks.append(("Subject model: bias and inconsistency per participant", m.subject_bias))
        if m.censoring is not None:
            blocks.append(
                (
                    "Kaplan-Meier time per condition (target not reached = censored at the attempt's time; "
                    "mean restricted to the longest time)",
                    m.censoring,
                )
            )
        if m.screening is not None:
            blocks.append(
                ("Subject screening (ITU-T P.913 style: reject if r1 < 0.75 and r2 < 0.8)", m.screening)
            )
        for name, df in blocks:
            h.append(f"<h3>{html.escape(name)}</h3>" + html_table(df))
            md += [f"### {name}", "", md_table(df), ""]
        if m.order_effect is not None:
            oe = m.order_effect
            txt = (
                f"Order effect: Spearman rho between test-trial position and value = {oe['rho']:.3f} "
                f"(p = {oe['p']:.3g}, n = {oe['n']})."
            )
            h.append(f"<p class='note'>{html.escape(txt)}</p>")
            md += [f"_{txt}_", ""]
        for note in [
            *m.notes,
            *([m.anova_note] if m.anova_note else []),
            *([m.subject_note] if m.subject_note else []),
        ]:
            h.append(f"<p class='note'>{html.escape(note)}</p>")
            md += [f"_{note}_", ""]
        h.append("</section>")
    if a.ssq is not None:
        png = out / "ssq.png"
        plot_ssq(a, png, pdf)
        files["ssq"] = png
        h.append("<section id='ssq'><h2>Simulator Sickness Questionnaire</h2>")
        h.append(
            "<p class='note'>Kennedy et al. (1993) weights: nausea x9.54, oculomotor x7.58, disorientation "
            "x13.92, total x3.74.</p>"
        )
        h.append(f"<img class='plot' alt='SSQ scores' src='{png.name}'>")
        md += ["## Simulator Sickness Questionnaire", "", f"![SSQ]({png.name})", ""]
        for name, df in (
            ("SSQ scores by phase", a.ssq.summary),
            ("Phase comparison (paired t, Wilcoxon)", a.ssq.comparison),
        ):
            h.append(f"<h3>{name}</h3>" + html_table(df))
            md += [f"### {name}", "", md_table(df), ""]
        h.append("</section>")
    h.append("</body></html>")
    files["html"] = out / "index.html"
    files["html"].write_text("\n".join(h))
    files["markdown"] = out / "report.md"
    files["markdown"].write_text("\n".join(md))
    files["json"] = out / "analysis.json"
    files["json"].write_text(json.dumps(to_jsonable(a), indent=1))
    return files
