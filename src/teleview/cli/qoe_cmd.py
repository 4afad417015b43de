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


def _load_inputs(data: Path, study: Path | None, plan: Path | None):
    from teleview.qoe.data import QoEDataError, load_table
    from teleview.qoe.plan import StudyError, load_study

    try:
        st = load_study(study) if study else None
    except StudyError as exc:
        fail(str(exc))
    pl = _read_plan(plan) if plan is not None else None
    try:
        table = load_table(data, st, pl)
    except (QoEDataError, FileNotFoundError, ValueError) as exc:
        fail(str(exc))
    return table, st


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
    seed: int = typer.Option(0),
    force: bool = typer.Option(False, "--force", help=FORCE_HELP),
) -> None:
    """Write synthetic study data (ratings, task metrics, SSQ) to try the tools or rehearse an analysis."""

    import math

    from teleview.files import check_output
    from teleview.qoe.data import write_table
    from teleview.qoe.plan import StudyError, load_study, make_plan
    from teleview.qoe.simulate import SimulationSettings, simulate

    _participants(participants)
    for name, v in (("--drop", drop), ("--recovery", recovery)):
        if not (math.isfinite(v) and abs(v) <= 100):
            fail(f"{name} must be a finite number of rating units (|x| <= 100), got {v}")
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
    table = simulate(st, pl, SimulationSettings(first_factor_drop=drop, recovery=recovery, seed=seed))
    write_table(table, out)
    typer.echo(
        f"{out}: {len(table)} observations of {table['participant'].nunique()} participants (synthetic)"
    )


@qoe_app.command("validate")
def validate_cmd(
    data: Path = typer.Argument(..., help="long data table (.csv or .parquet)"),
    study: Path | None = typer.Option(None, help="study TOML: checks factors, levels, measures and scales"),
    plan: Path | None = typer.Option(None, help="plan CSV: checks participants and each trial's levels"),
) -> None:
    """Check a data table; lists every problem with its row and column and exits with code 2 if there is any."""
    table, _ = _load_inputs(data, study, plan)
    typer.echo(f"{data}: OK, {len(table)} rows, {table['participant'].nunique()} participants")


@qoe_app.command("analyse")
def analyse_cmd(
    data: Path = typer.Argument(..., help="long data table (.csv or .parquet)"),
    study: Path | None = typer.Option(None, help="study TOML"),
    plan: Path | None = typer.Option(None, help="plan CSV"),
    json_out: Path | None = typer.Option(None, "--json", help="write the full analysis as JSON"),
    ci: str = typer.Option("t", help="confidence interval method: t or bootstrap"),
    force: bool = typer.Option(False, "--force", help=FORCE_HELP),
) -> None:
    """Print MOS per condition and the repeated-measures ANOVA for each measure (and the SSQ comparison)."""
    import json

    from rich.console import Console
    from rich.table import Table

    from teleview.files import check_output, write_text
    from teleview.qoe.analysis import analyse, to_jsonable

    _ci_method(ci)
    if json_out is not None:
        check_output(json_out, force=force, inputs=[data, study, plan], option="--json")
    table, st = _load_inputs(data, study, plan)
    a = analyse(table, st, ci_method=ci)
    con = Console()
    for m in a.measures:
        t = Table(title=f"{m.measure}: MOS ({a.confidence:.0%} CI), n = {m.n_participants}")
        for c in [*a.factors, "MOS", "CI"]:
            t.add_column(c)
        for r in m.mos.itertuples(index=False):
            d = r._asdict()
            t.add_row(
                *[str(d[f]) for f in a.factors], f"{d['mos']:.3f}", f"[{d['ci_low']:.3f}, {d['ci_high']:.3f}]"
            )
        con.print(t)
        if m.anova is not None:
            at = Table(title=f"{m.measure}: repeated-measures ANOVA")
            for c in ["source", "F", "df", "p", "eps_GG", "p_GG", "np2", "ng2"]:
                at.add_column(c)
            for e in m.anova.effects:
                at.add_row(
                    e.source,
                    f"{e.f:.3f}",
                    f"{e.df}, {e.df_error}",
                    f"{e.p:.4g}",
                    f"{e.eps_gg:.3f}",
                    f"{e.p_gg:.4g}",
                    f"{e.np2:.3f}",
                    f"{e.ng2:.3f}",
                )
            con.print(at)
        if m.anova_note:
            con.print(f"[dim]{m.anova_note}[/dim]")
    if a.ssq is not None:
        con.print(a.ssq.comparison.to_string(index=False))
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
