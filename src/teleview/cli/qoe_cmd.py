"""`teleview qoe`: quality-of-experience studies: plan, simulate, validate, analyse, report, power."""

from __future__ import annotations

from pathlib import Path

import typer

from teleview.cli.errors import fail

qoe_app = typer.Typer(
    name="qoe",
    help="Quality-of-experience studies (thesis Papers IV-V): trial plans from a study TOML, validation of the "
    "long data table, MOS with CI, repeated-measures ANOVA with sphericity corrections, paired t-tests, SSQ, "
    "subject screening, an HTML/Markdown report, and sample-size planning.",
    no_args_is_help=True,
)


def register(app: typer.Typer) -> None:
    app.add_typer(qoe_app, name="qoe")


def _load_inputs(data: Path, study: Path | None, plan: Path | None):
    from teleview.qoe.data import QoEDataError, load_table
    from teleview.qoe.plan import StudyError, load_study

    try:
        st = load_study(study) if study else None
    except StudyError as exc:
        fail(str(exc))
    pl = None
    if plan is not None:
        import pandas as pd

        if not plan.exists():
            fail(f"{plan}: plan file not found")
        pl = pd.read_csv(plan, dtype={"participant": str})
    try:
        table = load_table(data, st, pl)
    except (QoEDataError, FileNotFoundError, ValueError) as exc:
        fail(str(exc))
    return table, st


@qoe_app.command("plan")
def plan_cmd(
    study: Path = typer.Argument(..., help="study TOML (factors, levels, measures, order scheme)"),
    participants: int = typer.Option(..., "--participants", "-n", min=1, help="number of participants"),
    out: Path = typer.Option(Path("plan.csv"), "--out", "-o", help="plan CSV to write"),
    order: str | None = typer.Option(None, help="override the study's order: random or latin_square"),
    seed: int | None = typer.Option(None, help="override the study's seed"),
) -> None:
    """Write the per-participant trial plan: training trials, then every condition in a seeded random order or a
    balanced (Williams) Latin square order."""
    import dataclasses

    from teleview.qoe.plan import ORDER_SCHEMES, StudyError, load_study, make_plan

    try:
        st = load_study(study)
    except StudyError as exc:
        fail(str(exc))
    if order is not None:
        if order not in ORDER_SCHEMES:
            fail(f"--order: {order!r} is not one of {list(ORDER_SCHEMES)}")
        st = dataclasses.replace(st, order=order)
    if seed is not None:
        st = dataclasses.replace(st, seed=seed)
    plan = make_plan(st, participants)
    plan.to_csv(out, index=False)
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
) -> None:
    """Write synthetic study data (ratings, task metrics, SSQ) to try the tools or rehearse an analysis."""
    import pandas as pd

    from teleview.qoe.data import write_table
    from teleview.qoe.plan import StudyError, load_study, make_plan
    from teleview.qoe.simulate import SimulationSettings, simulate

    try:
        st = load_study(study)
    except StudyError as exc:
        fail(str(exc))
    pl = pd.read_csv(plan, dtype={"participant": str}) if plan else make_plan(st, participants)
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
    """Check a data table; lists every problem with its row and column and exits 1 if there is any."""
    table, _ = _load_inputs(data, study, plan)
    typer.echo(f"{data}: OK, {len(table)} rows, {table['participant'].nunique()} participants")


@qoe_app.command("analyse")
def analyse_cmd(
    data: Path = typer.Argument(..., help="long data table (.csv or .parquet)"),
    study: Path | None = typer.Option(None, help="study TOML"),
    plan: Path | None = typer.Option(None, help="plan CSV"),
    json_out: Path | None = typer.Option(None, "--json", help="write the full analysis as JSON"),
    ci: str = typer.Option("t", help="confidence interval method: t or bootstrap"),
) -> None:
    """Print MOS per condition and the repeated-measures ANOVA for each measure (and the SSQ comparison)."""
    import json

    from rich.console import Console
    from rich.table import Table

    from teleview.qoe.analysis import analyse, to_jsonable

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
        json_out.write_text(json.dumps(to_jsonable(a), indent=1))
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
) -> None:
    """Write the HTML and Markdown report: per measure a MOS plot with CI and an interaction plot, the ANOVA and
    t-test tables, normality, subject screening, and the SSQ scores."""
    from teleview.qoe.analysis import analyse
    from teleview.qoe.report import write_report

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
    from teleview.qoe.power import (
        paired_power,
        paired_sample_size,
        rm_anova_sample_size,
        sd_of_difference,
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
        m = rm_anova_sample_size(levels, eta2, rho, epsilon, power, alpha)
        typer.echo(
            f"RM ANOVA, {levels} levels, eta2_p = {eta2}, rho = {rho}, eps = {epsilon}: {m} participants"
        )
