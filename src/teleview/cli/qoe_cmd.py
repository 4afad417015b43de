"""`teleview qoe`: quality-of-experience studies: plan, simulate, validate, analyse, report, power."""

from __future__ import annotations

from pathlib import Path

import typer

from teleview.cli.errors import FORCE_HELP, fail

qoe_app = typer.Typer(
    name="qoe",
    help="Quality-of-experience studies (thesis Papers IV-V): trial plans from a study TOML, validation of the "
    "long data table, MOS with CI, repeated-measures ANOVA with sphericity corrections, paired t-tests, SSQ, "
    "subject screening, an HTML/Markdown report, and sample-size planning.",
    no_args_is_help=True,
)


def register(app: typer.Typer) -> None:
    app.add_typer(qoe_app, name="qoe")


#: most participants a plan or a simulation is made for
MAX_PARTICIPANTS = 100_000


def _read_plan(plan: Path):
    """A plan CSV as written by `teleview qoe plan`; a missing or unreadable file is a one-line error."""
    import pandas as pd

    if not plan.is_file():
        fail(f"{plan}: plan file not found")
    try:
        pl = pd.read_csv(plan, dtype={"participant": str}, encoding="utf-8")
    except UnicodeDecodeError as exc:
        fail(f"{plan}: not UTF-8 text (byte {exc.start}); expected a plan CSV written by `teleview qoe plan`")
    except (pd.errors.EmptyDataError, pd.errors.ParserError) as exc:
        fail(f"{plan}: not a plan CSV ({exc})")
    if "participant" not in pl.columns or pl.empty:
        fail(f"{plan}: expected a plan CSV with a participant column and one row per trial")
    return pl


def _participants(n: int) -> int:
    if not 1 <= n <= MAX_PARTICIPANTS:
        fail(f"--participants must be 1 to {MAX_PARTICIPANTS}, got {n}")
    return n


def _load_inputs(data: Path, study: Path | None, plan: Path | None, complete: bool = False, with_plan=False):
    from teleview.qoe.data import QoEDataError, load_table
    from teleview.qoe.plan import StudyError, load_study

    try:
        st = load_study(study) if study else None
    except StudyError as exc:
        fail(str(exc))
    pl = _read_plan(plan) if plan is not None else None
    try:
        table = load_table(data, st, pl, complete=complete)
    except (QoEDataError, FileNotFoundError, ValueError) as exc:
        fail(str(exc))
    return (table, st, pl) if with_plan else (table, st)


def _console():
    """A console as wide as the terminal (80 columns when output is not a terminal); tables fold long words."""
    from rich.console import Console

    return Console()


def _table(title: str, columns: list[str], rows: list[list[str]]):
    """A rich table whose columns are never narrower than their longest word (so a level name is never cut or
    split); on a terminal too narrow even for that, words fold rather than end in an ellipsis."""
    from rich import box
    from rich.console import Console
    from rich.table import Table

    t = Table(title=title, title_justify="left", box=box.SIMPLE_HEAD, pad_edge=False)
    widths = [max((len(w) for cell in [c, *[r[i] for r in rows]] for w in str(cell).split()), default=1)
              for i, c in enumerate(columns)]  # fmt: skip
    fits = sum(widths) + 2 * len(columns) <= Console().width
    for i, c in enumerate(columns):
        t.add_column(
            c, overflow="fold", justify="left" if i == 0 else "right", min_width=widths[i] if fits else None
        )
    for r in rows:
        t.add_row(*r)
    return t


def _ci_method(ci: str) -> None:
    if ci not in ("t", "bootstrap"):
        fail(f"--ci must be t or bootstrap, got {ci!r}")


@qoe_app.command("plan")
def plan_cmd(
    study: Path = typer.Argument(..., help="study TOML (factors, levels, measures, order scheme)"),
    participants: int = typer.Option(..., "--participants", "-n", min=1, help="number of participants"),
    out: Path = typer.Option(Path("plan.csv"), "--out", "-o", help="plan CSV to write"),
    order: str | None = typer.Option(None, help="override the study's order: random or latin_square"),
    seed: int | None = typer.Option(None, help="override the study's seed"),
    force: bool = typer.Option(False, "--force", help=FORCE_HELP),
) -> None:
    """Write the per-participant trial plan: training trials, then every condition in a seeded random order or a
    balanced (Williams) Latin square order."""
    import dataclasses

    from teleview.files import check_output, replacing
    from teleview.qoe.plan import ORDER_SCHEMES, StudyError, load_study, make_plan

    _participants(participants)
    if seed is not None and not 0 <= seed < 2**63:
        fail(f"--seed must be 0 to 2**63 - 1, got {seed}")
    if order is not None and order not in ORDER_SCHEMES:
        fail(f"--order: {order!r} is not one of {list(ORDER_SCHEMES)}")
    check_output(out, force=force, inputs=[study])
    try:
        st = load_study(study)
    except StudyError as exc:
        fail(str(exc))
    if order is not None:
        st = dataclasses.replace(st, order=order)
    if seed is not None:
        st = dataclasses.replace(st, seed=seed)
    plan = make_plan(st, participants)
    with replacing(out) as tmp:
        plan.to_csv(tmp, index=False)
    n_test = int((plan["phase"] == "test").sum() / participants)
    typer.echo(
        f"{out}: {participants} participants x {n_test} test trials ({st.order} order, seed {st.seed}), "
        f"{st.training_trials} training trials each"
    )


@qoe_app.command("simulate")
def simulate_cmd(
    study: Path = typer.Argument(..., help="study TOML"),
    out: Path = typer.Option(Path("data.csv"), "--out", "-o", help="data table to write (.csv or .parquet)"),
    plan: Path | None = typer.Option(None, help="plan CSV (default: a fresh plan for --participants)"),
    participants: int = typer.Option(27, "--participants", "-n", min=1),
    drop: float = typer.Option(1.5, help="rating units lost at the first factor's second level"),
    recovery: float = typer.Option(0.4, help="share of that loss the second factor's other levels recover"),
    failed: float = typer.Option(
        0.0,
        help="share of attempts (0-1) that end at --attempt-limit without reaching the target: time_to_target_s "
        "recorded there with censored = 1, counts 0, other task metrics not written",
    ),
    missing: float = typer.Option(0.0, help="share of rating answers (0-1) left missing"),
    attempt_limit: float = typer.Option(120.0, help="attempt limit, seconds"),
    seed: int = typer.Option(0),
    force: bool = typer.Option(False, "--force", help=FORCE_HELP),
) -> None:
    """Write synthetic study data (ratings, task metrics, SSQ) to try the tools or rehearse an analysis, with
    failed attempts and missing answers if asked."""

    import math

    from teleview.files import check_output
    from teleview.qoe.data import write_table
    from teleview.qoe.plan import StudyError, load_study, make_plan
    from teleview.qoe.simulate import SimulationSettings, simulate

    _participants(participants)
    for name, v in (("--drop", drop), ("--recovery", recovery)):
        if not (math.isfinite(v) and abs(v) <= 100):
            fail(f"{name} must be a finite number of rating units (|x| <= 100), got {v}")
    for name, v in (("--failed", failed), ("--missing", missing)):
        if not 0 <= v <= 1:
            fail(f"{name} must be a share from 0 to 1, got {v}")
    if not (math.isfinite(attempt_limit) and 0 < attempt_limit <= 1e6):
        fail(f"--attempt-limit must be in (0, 1000000] seconds, got {attempt_limit}")
    if not 0 <= seed < 2**63:
        fail(f"--seed must be 0 to 2**63 - 1, got {seed}")
    if out.suffix.lower() not in (".csv", ".parquet", ".pq"):
        fail(f"--out {out}: expected a .csv or .parquet file name")
    check_output(out, force=force, inputs=[study, plan])
    try:
        st = load_study(study)
    except StudyError as exc:
        fail(str(exc))
    pl = _read_plan(plan) if plan else make_plan(st, participants)
    settings = SimulationSettings(
        first_factor_drop=drop,
        recovery=recovery,
        seed=seed,
        failed_attempts=failed,
        missing_votes=missing,
        attempt_limit_s=attempt_limit,
    )
    table = simulate(st, pl, settings)
    write_table(table, out)
    extra = ""
    if "censored" in table.columns:
        extra += f", {int(table['censored'].sum())} not reached within {attempt_limit:g} s (censored)"
    if missing > 0:
        extra += f", {int(table['value'].isna().sum())} empty answers"
    typer.echo(
        f"{out}: {len(table)} observations of {table['participant'].nunique()} participants (synthetic){extra}"
    )


@qoe_app.command("validate")
def validate_cmd(
    data: Path = typer.Argument(..., help="long data table (.csv or .parquet)"),
    study: Path | None = typer.Option(None, help="study TOML: checks factors, levels, measures and scales"),
    plan: Path | None = typer.Option(None, help="plan CSV: checks participants and each trial's levels"),
    complete: bool = typer.Option(
        False, "--complete", help="also refuse missing observations (an empty value, or no row for a measure)"
    ),
) -> None:
    """Check a data table; lists every problem with its row and column and exits with code 2 if there is any.
    Missing observations are not problems unless --complete: they are counted, per measure, and each analysis
    says how it treats them (docs/qoe.md)."""
    from teleview.qoe.data import missing_observations

    table, st, pl = _load_inputs(data, study, plan, complete=complete, with_plan=True)
    typer.echo(f"{data}: OK, {len(table)} rows, {table['participant'].nunique()} participants")
    if "censored" in table.columns and table["censored"].any():
        c = table[table["censored"]]
        per = ", ".join(f"{m} {n}" for m, n in c.groupby("measure").size().items())
        typer.echo(f"  target not reached (censored at the attempt's time): {per}")
    miss = missing_observations(table, st, pl)
    if miss.empty:
        typer.echo("  no missing observations")
    else:
        per = miss.groupby(["measure", "reason"]).size()
        typer.echo(
            f"  {len(miss)} missing observations ({'per planned trial' if pl is not None else 'per condition'}): "
            + ", ".join(f"{m} {n} ({r})" for (m, r), n in per.items())
        )


@qoe_app.command("analyse")
def analyse_cmd(
    data: Path = typer.Argument(..., help="long data table (.csv or .parquet)"),
    study: Path | None = typer.Option(None, help="study TOML"),
    plan: Path | None = typer.Option(None, help="plan CSV"),
    json_out: Path | None = typer.Option(None, "--json", help="write the full analysis as JSON"),
    ci: str = typer.Option("t", help="confidence interval method: t or bootstrap"),
    force: bool = typer.Option(False, "--force", help=FORCE_HELP),
) -> None:
    """Print per measure MOS per condition with its CI and, for ratings, the P.913 subject model's quality (MOS
    corrected for each participant's bias and inconsistency) with its CI; the repeated-measures ANOVA; what is
    missing and how each analysis treats it; for task times that did not reach the target, the Kaplan-Meier
    median; and the SSQ comparison."""
    import json

    from teleview.files import check_output, write_text
    from teleview.qoe.analysis import analyse, to_jsonable

    _ci_method(ci)
    if json_out is not None:
        check_output(json_out, force=force, inputs=[data, study, plan], option="--json")
    table, st = _load_inputs(data, study, plan)
    a = analyse(table, st, ci_method=ci)
    con = _console()
    ci_head = f"{a.confidence:.0%} CI"
    for m in a.measures:
        sm = m.subject_quality
        cols = [*a.factors, "MOS", ci_head, "n"] + (["P.913 ψ", f"ψ {ci_head}"] if sm is not None else [])
        rows = []
        for k, r in enumerate(m.mos.itertuples(index=False)):
            d = r._asdict()
            cells = [str(d[f]) for f in a.factors]
            cells += [f"{d['mos']:.3f}", f"{d['ci_low']:.2f}–{d['ci_high']:.2f}", str(d["n"])]
            if sm is not None:
                q = sm.iloc[k]
                cells += [f"{q['quality']:.3f}", f"{q['ci_low']:.2f}–{q['ci_high']:.2f}"]
            rows.append(cells)
        con.print(_table(f"{m.measure}: MOS, n = {m.n_participants}", cols, rows))
        if m.subject_model is not None:
            b = m.subject_bias
            worst = b.loc[b["bias"].abs().idxmax()]
            con.print(
                f"subject model (ITU-T P.913 maximum likelihood, {m.subject_model.votes} votes): bias "
                f"{b['bias'].min():+.2f} to {b['bias'].max():+.2f} (largest {worst['participant']}), "
                f"inconsistency {b['inconsistency'].min():.2f} to {b['inconsistency'].max():.2f}; "
                f"|MOS - ψ| at most {m.subject_model.max_mos_difference:.3f}",
                highlight=False,
            )
        elif m.subject_note:
            con.print(f"[dim]{m.subject_note}[/dim]", highlight=False)
        if m.censoring is not None:
            unit = f" ({m.unit})" if m.unit else ""
            rows = [
                [
                    *[str(getattr(r, f)) for f in a.factors],
                    str(r.attempts),
                    str(r.not_reached),
                    f"{r.km_median:.2f}",
                    f"{r.ci_low:.2f}–{r.ci_high:.2f}",
                    f"{r.restricted_mean:.2f}",
                ]
                for r in m.censoring.itertuples(index=False)
            ]
            cols = [*a.factors, "attempts", "missed", "median", ci_head, "mean"]
            title = f"{m.measure}{unit}: Kaplan-Meier, target missed = censored at the attempt's time"
            con.print(_table(title, cols, rows))
            con.print("[dim]mean: restricted to the longest time observed[/dim]", highlight=False)
        if m.anova is not None:
            rows = [
                [
                    e.source.replace(" * ", " × "),
                    f"{e.f:.3f}",
                    f"{e.df}, {e.df_error}",
                    f"{e.p:.3g}",
                    f"{e.eps_gg:.3f}",
                    f"{e.p_gg:.3g}",
                    f"{e.np2:.3f}",
                    f"{e.ng2:.3f}",
                ]
                for e in m.anova.effects
            ]
            cols = ["source", "F", "df", "p", "ε GG", "p GG", "ηp²", "ηG²"]
            con.print(_table(f"{m.measure}: repeated-measures ANOVA, n = {m.anova.n_subjects}", cols, rows))
        for note in [*m.notes, *([m.anova_note] if m.anova_note else [])]:
            con.print(f"[dim]{note}[/dim]", highlight=False)
    if a.ssq is not None:
        rows = [
            [
                r.subscale,
                f"{r.phase_b}−{r.phase_a}",
                f"{r.mean_diff:+.2f}",
                f"{r.t:.3f}",
                f"{r.p:.3g}",
                f"{r.wilcoxon_W:.1f}",
                f"{r.wilcoxon_p:.3g}",
                str(r.n),
            ]
            for r in a.ssq.comparison.itertuples(index=False)
        ]
        cols = ["subscale", "phases", "mean diff", "t", "p", "Wilcoxon W", "p", "n"]
        con.print(_table("SSQ: phase comparison", cols, rows))
    if json_out is not None:
        write_text(json_out, json.dumps(to_jsonable(a), indent=1))
        con.print(f"wrote {json_out}")


@qoe_app.command("report")
def report_cmd(
    data: Path = typer.Argument(..., help="long data table (.csv or .parquet)"),
    out: Path = typer.Option(
        Path("qoe-report"), "--out", "-o", help="folder for index.html, report.md, plots"
    ),
    study: Path | None = typer.Option(None, help="study TOML (scales, questions, level order)"),
    plan: Path | None = typer.Option(None, help="plan CSV"),
    title: str | None = typer.Option(None, help="report title (default: the study name)"),
    ci: str = typer.Option("t", help="confidence interval method: t or bootstrap"),
    pdf: bool = typer.Option(False, "--pdf", help="also write report.pdf with every plot"),
    force: bool = typer.Option(False, "--force", help="write into an output folder that is not empty"),
) -> None:
    """Write the HTML and Markdown report: per measure a MOS plot with CI and an interaction plot, the ANOVA and
    t-test tables, normality, subject screening, and the SSQ scores."""
    from teleview.files import check_output
    from teleview.qoe.analysis import analyse
    from teleview.qoe.report import write_report

    _ci_method(ci)
    check_output(out, force=force, inputs=[data, study, plan], folder=True)
    table, st = _load_inputs(data, study, plan)
    files = write_report(analyse(table, st, ci_method=ci), out, title, pdf=pdf)
    typer.echo(
        f"{files['html']} ({len([k for k in files if k not in ('html', 'markdown', 'json', 'pdf')])} plots), "
        f"{files['markdown']}, {files['json']}"
    )


@qoe_app.command("power")
def power_cmd(
    delta: float = typer.Option(1.0, help="MOS difference to detect (scale units)"),
    sd: float = typer.Option(1.0, help="rating standard deviation within a condition"),
    rho: float = typer.Option(0.5, help="correlation of a participant's ratings across conditions"),
    power: float = typer.Option(0.8, help="target power"),
    alpha: float = typer.Option(0.05, help="significance level (two-sided)"),
    levels: int = typer.Option(0, help="also size a within-factor ANOVA with this many levels (0: skip)"),
    eta2: float = typer.Option(0.06, help="partial eta squared for the ANOVA sizing"),
    epsilon: float = typer.Option(1.0, help="sphericity epsilon for the ANOVA sizing"),
) -> None:
    """How many participants a within-subject study needs to detect a MOS difference (paired t-test) and,
    optionally, a within-factor effect (repeated-measures ANOVA, G*Power's formula)."""
    import math

    from teleview.qoe.power import (
        paired_power,
        paired_sample_size,
        rm_anova_sample_size,
        sd_of_difference,
    )

    checks = (
        ("--delta", delta, math.isfinite(delta) and 0 < abs(delta) <= 1e6, "a non-zero MOS difference"),
        ("--sd", sd, math.isfinite(sd) and 0 < sd <= 1e6, "a positive standard deviation"),
        ("--rho", rho, -1 < rho < 1, "a correlation between -1 and 1 (exclusive)"),
        ("--power", power, 0 < power < 1, "a probability between 0 and 1 (exclusive)"),
        ("--alpha", alpha, 0 < alpha < 1, "a probability between 0 and 1 (exclusive)"),
        ("--levels", levels, levels == 0 or 2 <= levels <= 100, "0 (skip) or 2 to 100 levels"),
        ("--eta2", eta2, 0 < eta2 < 1, "a partial eta squared between 0 and 1 (exclusive)"),
        ("--epsilon", epsilon, 0 < epsilon <= 1, "a sphericity epsilon in (0, 1]"),
    )
    for name, value, ok, expected in checks:
        if not ok:
            fail(f"{name} {value}: expected {expected}")
    if levels >= 2 and epsilon < 1 / (levels - 1):
        fail(
            f"--epsilon {epsilon}: expected at least 1 / (levels - 1) = {1 / (levels - 1):.4g} for {levels} levels"
        )
    sdd = sd_of_difference(sd, rho)
    try:
        n = paired_sample_size(delta, sdd, power, alpha)
    except ValueError as exc:
        fail(str(exc))
    typer.echo(
        f"paired t-test: delta = {delta} MOS, sd = {sd}, rho = {rho} -> sd_diff = {sdd:.3f}, "
        f"d_z = {abs(delta) / sdd:.3f}: {n} participants for power {power} at alpha {alpha}"
    )
    for k in sorted({max(2, n // 2), n, 2 * n, 27}):
        typer.echo(f"  n = {k:4d}: power {paired_power(k, abs(delta) / sdd, alpha):.3f}")
    if levels >= 2:
        try:
            m = rm_anova_sample_size(levels, eta2, rho, epsilon, power, alpha)
        except ValueError as exc:
            fail(str(exc))
        typer.echo(
            f"RM ANOVA, {levels} levels, eta2_p = {eta2}, rho = {rho}, eps = {epsilon}: {m} participants"
        )
