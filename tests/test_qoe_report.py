"""End to end: `teleview qoe plan | simulate | validate | analyse | report`, and the HTML report rendered in headless
Chromium (playwright) with every plot loaded."""

from __future__ import annotations

import json
import re
import shutil
from pathlib import Path

import pytest
from typer.testing import CliRunner

from teleview.cli.main import app

EXAMPLE = Path(__file__).resolve().parent.parent / "examples" / "qoe" / "study.toml"
runner = CliRunner()


def _chromium() -> str | None:
    for name in ("chromium", "chromium-browser", "google-chrome"):
        path = shutil.which(name)
        if path:
            return path
    return None


@pytest.fixture(scope="module")
def study_run(tmp_path_factory):
    d = tmp_path_factory.mktemp("qoe")
    plan, data, rep = d / "plan.csv", d / "data.csv", d / "report"
    r = runner.invoke(app, ["qoe", "plan", str(EXAMPLE), "--participants", "12", "--out", str(plan)])
    assert r.exit_code == 0, r.output
    r = runner.invoke(app, ["qoe", "simulate", str(EXAMPLE), "--plan", str(plan), "--out", str(data)])
    assert r.exit_code == 0, r.output
    r = runner.invoke(app, ["qoe", "validate", str(data), "--study", str(EXAMPLE), "--plan", str(plan)])
    assert r.exit_code == 0 and "OK" in r.output, r.output
    r = runner.invoke(
        app,
        [
            "qoe",
            "report",
            str(data),
            "--study",
            str(EXAMPLE),
            "--plan",
            str(plan),
            "--out",
            str(rep),
            "--pdf",
        ],
    )
    assert r.exit_code == 0, r.output
    return d, plan, data, rep


def test_report_files_and_analysis_json(study_run):
    _, _, _, rep = study_run
    a = json.loads((rep / "analysis.json").read_text())
    measures = [m["measure"] for m in a["measures"]]
    assert len(measures) == 8 and a["n_participants"] == 12
    td = next(m for m in a["measures"] if m["measure"] == "task_difficulty")
    view = next(e for e in td["anova"] if e["source"] == "viewpoint")
    assert view["p"] < 0.01  # the simulated 1.5-unit viewpoint drop is found
    ground = [r["mos"] for r in td["mos"] if r["viewpoint"] == "ground"]
    overhead = [r["mos"] for r in td["mos"] if r["viewpoint"] == "overhead"]
    assert max(ground) < min(overhead)
    assert a["ssq"]["comparison"][0]["phase_a"] == "pre"
    md = (rep / "report.md").read_text()
    for m in measures:
        assert f"![MOS of {m}](mos_{m}.png)" in md and (rep / f"mos_{m}.png").stat().st_size > 5000
        assert (rep / f"interaction_{m}.png").exists()
    assert "| source | df | df_error | F | p |" in md
    assert "- viewpoint: F(1, 11) = " in md  # the findings line of the significant viewpoint effect
    pdf = (rep / "report.pdf").read_bytes()
    assert pdf.startswith(b"%PDF") and len(re.findall(rb"/Type\s*/Page\b", pdf)) == 8 * 2 + 1


def test_report_renders_in_headless_chromium(study_run, artifacts_dir):
    playwright = pytest.importorskip("playwright.sync_api")
    exe = _chromium()
    if exe is None:
        pytest.skip("no chromium on PATH (the Makefile's APT_PACKAGES installs it)")
    _, _, _, rep = study_run
    with playwright.sync_playwright() as p:
        browser = p.chromium.launch(executable_path=exe, args=["--no-sandbox"])
        page = browser.new_page(viewport={"width": 1200, "height": 900})
        page.goto((rep / "index.html").as_uri())
        page.wait_for_load_state("load")
        imgs = page.eval_on_selector_all(
            "img.plot",
            "els => els.map(e => [e.getAttribute('src'), e.complete, e.naturalWidth, e.naturalHeight])",
        )
        assert len(imgs) == 8 * 2 + 1  # MOS + interaction per measure, and the SSQ plot
        for src, complete, w, h in imgs:
            assert complete and w > 300 and h > 200, src
        assert page.locator("h2").count() == 9
        assert page.locator("table").count() >= 8 * 4
        assert "Repeated-measures ANOVA" in page.inner_text("body")
        page.screenshot(path=str(artifacts_dir / "qoe_report.png"), full_page=False)
        browser.close()


def test_analyse_and_power_commands(study_run):
    d, plan, data, _ = study_run
    out = d / "a.json"
    r = runner.invoke(app, ["qoe", "analyse", str(data), "--study", str(EXAMPLE), "--json", str(out)])
    assert r.exit_code == 0, r.output
    assert "repeated-measures ANOVA" in r.output and json.loads(out.read_text())["measures"]
    r = runner.invoke(app, ["qoe", "power", "--delta", "1", "--sd", "1.1", "--rho", "0.5", "--levels", "4"])
    assert r.exit_code == 0, r.output
    assert "12 participants for power 0.8" in r.output  # statsmodels' TTestPower gives n = 11.4 -> 12


def test_validate_command_reports_row_and_column(study_run, tmp_path):
    _, plan, data, _ = study_run
    lines = data.read_text().splitlines()
    header = lines[0].split(",")
    cells = lines[3].split(",")  # data row 3
    cells[header.index("value")] = "9"
    lines[3] = ",".join(cells)
    bad = tmp_path / "bad.csv"
    bad.write_text("\n".join(lines) + "\n")
    r = runner.invoke(app, ["qoe", "validate", str(bad), "--study", str(EXAMPLE), "--plan", str(plan)])
    assert r.exit_code == 2
    assert "row 3, column 'value'" in r.output and "off the scale" in r.output


def test_plan_command_latin_square_and_bad_order(tmp_path):
    out = tmp_path / "p.csv"
    r = runner.invoke(
        app, ["qoe", "plan", str(EXAMPLE), "-n", "8", "--order", "latin_square", "--out", str(out)]
    )
    assert r.exit_code == 0 and "latin_square" in r.output
    r = runner.invoke(app, ["qoe", "plan", str(EXAMPLE), "-n", "8", "--order", "shuffle", "--out", str(out)])
    assert r.exit_code == 2 and "--order: 'shuffle' is not one of" in r.output


def test_order_effect_matches_scipy_and_three_factor_report(tmp_path):
    """A three-factor study: the ANOVA has 7 effects, the plots combine the second and third factors, and the
    order effect is Spearman's rho of value against test-trial position (scipy.stats.spearmanr)."""
    from scipy import stats

    from teleview.qoe.analysis import analyse
    from teleview.qoe.data import validate
    from teleview.qoe.plan import make_plan, study_from_dict
    from teleview.qoe.report import write_report
    from teleview.qoe.simulate import simulate

    st = study_from_dict(
        {
            "study": {"seed": 3, "training_trials": 1},
            "factors": [
                {"name": "view", "levels": ["o", "g"]},
                {"name": "aug", "levels": ["n", "a"]},
                {"name": "light", "levels": ["day", "night"]},
            ],
            "measures": [{"name": "q", "kind": "rating", "scale": "acr5"}],
        }
    )
    plan = make_plan(st, 6)
    table = validate(simulate(st, plan), st, plan)
    a = analyse(table, st)
    m = a.measure("q")
    assert len(m.anova.effects) == 7
    test = table[(table.phase == "test")].copy()
    pos = test["trial"].astype(int) - 1  # one training trial first
    ref = stats.spearmanr(pos, test["value"])
    assert m.order_effect["rho"] == pytest.approx(ref.statistic)
    assert m.order_effect["p"] == pytest.approx(ref.pvalue)
    files = write_report(a, tmp_path / "r3")
    assert files["mos_q"].stat().st_size > 5000 and files["interaction_q"].exists()
    assert "Order effect: Spearman rho" in files["html"].read_text()
