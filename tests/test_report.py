"""The HTML report: self-contained (figures as data URIs, no script, no network), with the
mission, the trial table, the checks and, for a simulated run, measured next to predicted
errors; it renders in headless Chromium; the run folder is never touched."""

from __future__ import annotations

import base64
import json
import re
import shutil
import subprocess
from pathlib import Path

import numpy as np
import pytest

from gcs_ilc import plots, report
from gcs_ilc.checks import run_checks
from gcs_ilc.cli import main
from gcs_ilc.errors import RunFolderError
from gcs_ilc.runs import RunFolder

from .test_plots import PNG_MAGIC, RUN_D1, RUN_TILC, tree_hash

N_FIGURES = len(plots.RUN_FIGURES) + len(plots.BODE_FIGURES)


@pytest.fixture
def run_copy(tmp_path):
    """A copy of the design-1 run, so the default report path (beside it) lands in tmp."""
    dst = tmp_path / "short-design1"
    shutil.copytree(RUN_D1, dst)
    return dst


@pytest.fixture(scope="module")
def rendered(tmp_path_factory):
    """The design-1 run's report, written once by ``gcs-ilc report RUN`` (in-process) to its
    default path beside a copy of the run, for the tests that only read it (rendering the eight
    figures is most of a report's cost). The copy's tree hash is taken before and after."""
    run = tmp_path_factory.mktemp("rendered") / "short-design1"
    shutil.copytree(RUN_D1, run)
    before = tree_hash(run)
    code, printed = _cli_report(run)
    return {"run": run, "code": code, "printed": printed, "before": before, "after": tree_hash(run)}


@pytest.fixture
def stub_pngs(monkeypatch):
    """For the tests that read the report's tables only: every figure is still built, but
    rendered as a bare PNG signature (the ``rendered`` report above holds the real pixels)."""
    monkeypatch.setattr(plots, "figure_png", lambda fig: PNG_MAGIC)


def _cli_report(run: Path) -> tuple[int, str]:
    import contextlib
    import io

    buf = io.StringIO()
    with contextlib.redirect_stdout(buf):
        code = main(["report", str(run)])
    return code, buf.getvalue()


def _report_text(rendered) -> str:
    return (rendered["run"].parent / "short-design1.report.html").read_text()


def images(text: str) -> list[str]:
    return re.findall(r'<img alt="([^"]+)" src="data:image/png;base64,([^"]+)"', text)


def test_default_path_is_beside_the_run_folder_and_the_folder_is_untouched(rendered):
    out = rendered["run"].resolve().with_name("short-design1.report.html")
    assert rendered["code"] == 0 and Path(rendered["printed"].strip()).resolve() == out
    assert out.is_file()
    assert rendered["after"] == rendered["before"]
    assert report.default_report_path(rendered["run"]).resolve() == out  # what write_report uses


def test_report_is_self_contained_with_every_figure(rendered):
    text = _report_text(rendered)
    imgs = images(text)
    assert [alt for alt, _ in imgs] == list(plots.RUN_FIGURES) + list(plots.BODE_FIGURES)
    for _, data in imgs:
        assert base64.b64decode(data)[:8] == PNG_MAGIC
    assert text.count("<img") == N_FIGURES
    assert "<script" not in text.lower()
    assert not re.search(r'(src|href)="(?!data:)', text)  # nothing fetched from anywhere
    assert "http://" not in text and "https://" not in text


def test_report_has_the_trial_table_mission_and_checks(rendered):
    text = _report_text(rendered)
    trials = RunFolder.open(rendered["run"]).trials()
    table = text.split('<table id="trials">')[1].split("</table>")[0]
    rows = re.findall(r"<tr[^>]*>(.*?)</tr>", table.split("<tbody>")[1], re.S)
    assert len(rows) == len(trials) == 8
    for t, row in zip(trials, rows, strict=True):
        cells = re.findall(r"<td[^>]*>(.*?)</td>", row)
        assert cells[0] == str(t.trial)
        assert float(cells[3]) == pytest.approx(t.error_norm, rel=1e-5)
        assert float(cells[4]) == pytest.approx(t.error_norm / np.sqrt(61), rel=1e-5)
        assert float(cells[5]) == pytest.approx(np.max(np.abs(t.error_deg)), rel=1e-5)
        assert cells[7] == ("yes" if t.eq6 else "")  # converged: eq. (6), as in the exports
        assert cells[8] == ("yes" if t.converged else "")  # the mission's plateau rule
        assert cells[9] == ("yes" if t.law_updated else "")
    assert "<th>plateau reached</th>" in table and "<th>converged (eq. 6)</th>" in table
    assert 'id="fig-command"' in text and 'id="fig-error-rms-max"' in text
    assert 'class="updated"' in table  # law updates highlighted
    assert "name: short" in text and "cutoff_hz: 0.6" in text  # the mission YAML
    assert "||Lambda||" in text and "finite trial (N = 61)" in text  # check results


def test_simulated_run_shows_measured_next_to_predicted(tmp_path, stub_pngs):
    """Traditional ILC on model = plant, no noise: the measured final error equals ||Γe_0||."""
    run = tmp_path / "tilc"
    shutil.copytree(RUN_TILC, run)
    text = report.write_report(run).read_text()
    table = text.split('<table id="predicted-vs-measured">')[1].split("</table>")[0]
    row = re.search(r"e_a = Γe_0\|\|</td><td>([^<]+)</td><td>([^<]+)</td>", table)
    predicted = run_checks(RunFolder.open(run).mission).predicted_norms[1]
    assert float(row.group(1)) == pytest.approx(predicted, rel=1e-5)
    assert float(row.group(2)) == pytest.approx(predicted, rel=1e-5)


def test_flown_run_on_a_real_vehicle_has_no_prediction_table(run_copy, tmp_path, stub_pngs):
    meta = json.loads((run_copy / "run.json").read_text())
    meta.update(command="fly", connection="udpin:0.0.0.0:14550")
    (run_copy / "run.json").write_text(json.dumps(meta))
    text = report.write_report(run_copy, tmp_path / "r.html").read_text()
    assert "predicted-vs-measured" not in text
    assert '<table id="trials">' in text


def test_measured_stage_norms():
    trials = RunFolder.open(RUN_D1).trials()
    stages = report.measured_stage_norms(trials)
    assert [s[1] for s in stages] == [
        trials[0].error_norm,
        trials[3].error_norm,
        trials[6].error_norm,
        trials[7].error_norm,
    ]


def test_report_inside_the_run_folder_is_refused(run_copy):
    before = tree_hash(run_copy)
    with pytest.raises(RunFolderError, match="outside the run folder"):
        report.write_report(run_copy, run_copy / "report.html")
    assert tree_hash(run_copy) == before


def test_cli_report(rendered):
    assert rendered["code"] == 0
    assert Path(rendered["printed"].strip()).name == "short-design1.report.html"


def test_report_to_a_given_path(run_copy, tmp_path, monkeypatch):
    """``write_report(run, PATH)`` writes the rendered text to PATH and nowhere else (the
    rendering itself is stubbed: the shared report above covers it)."""
    monkeypatch.setattr(report, "render_report", lambda run_dir: f"<html>{Path(run_dir).name}")
    out = report.write_report(run_copy, tmp_path / "sub" / "r.html")
    assert out == tmp_path / "sub" / "r.html" and out.read_text() == "<html>short-design1"
    assert not run_copy.with_name("short-design1.report.html").exists()


# --- in a browser -------------------------------------------------------------------------
def _chromium() -> str | None:
    for name in ("chromium", "chromium-browser"):
        found = shutil.which(name)
        if found:
            return found
    return "/usr/bin/chromium" if Path("/usr/bin/chromium").is_file() else None


_PROBE = """<script>window.addEventListener("load", function () {
  var imgs = [];
  document.querySelectorAll("img").forEach(function (i) {
    imgs.push({alt: i.alt, w: i.naturalWidth, h: i.naturalHeight});
  });
  var out = document.createElement("pre");
  out.id = "probe";
  out.textContent = JSON.stringify({
    imgs: imgs,
    rows: document.querySelectorAll("#trials tbody tr").length,
    checks: document.querySelectorAll("#checks tbody tr").length
  });
  document.body.appendChild(out);
});</script>"""
_BROKEN = '<img alt="broken-control" src="data:image/png;base64,iVBORw0KGgoAAAAN">'


def test_report_renders_in_headless_chromium(rendered, tmp_path):
    """Loads the report from disk (file://, no server) and reads back, after the load event,
    every image's natural size and the table rows. A deliberately broken image proves that the
    probe would see a figure that fails to decode."""
    chromium = _chromium()
    if chromium is None:
        pytest.skip("chromium not found (Debian package 'chromium'; .ci/run installs it)")
    text = _report_text(rendered)
    probe_page = tmp_path / "probe.html"
    probe_page.write_text(text.replace("</body>", _BROKEN + _PROBE + "</body>"))
    cmd = [
        chromium,
        "--headless",
        "--no-sandbox",
        "--disable-gpu",
        "--disable-background-networking",
        "--disable-component-update",
        "--disable-sync",
        "--no-first-run",
        f"--user-data-dir={tmp_path / 'chromium-profile'}",
        "--dump-dom",
        probe_page.as_uri(),
    ]
    res = subprocess.run(cmd, capture_output=True, text=True, timeout=120)
    found = re.search(r'<pre id="probe">(.*?)</pre>', res.stdout, re.S)
    assert found, f"no probe output; exit {res.returncode}; stderr: {res.stderr[-2000:]}"
    result = json.loads(found.group(1).replace("&quot;", '"').replace("&amp;", "&"))
    assert result["rows"] == 8
    assert result["checks"] >= 2
    by_alt = {i["alt"]: i for i in result["imgs"]}
    assert by_alt.pop("broken-control")["w"] == 0
    assert sorted(by_alt) == sorted(plots.RUN_FIGURES + plots.BODE_FIGURES)
    for alt, img in by_alt.items():
        assert img["w"] >= 800 and img["h"] >= 480, alt
