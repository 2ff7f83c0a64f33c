"""The HTML report of a real smoke run: structure, numbers from metrics.json, figures, config."""

import base64
import io
import json
from html.parser import HTMLParser

import numpy as np
import pytest
import torch

torch.set_num_threads(1)


class _Page(HTMLParser):
    """Collects images, table rows (cell texts and the row's attributes), ids and <pre> text."""

    def __init__(self):
        super().__init__()
        self.images, self.rows, self.ids, self.pre = [], [], set(), {}
        self.verdicts = []
        self._row = None
        self._cell = None
        self._pre = None
        self.external = []

    def handle_starttag(self, tag, attrs):
        a = dict(attrs)
        if "id" in a:
            self.ids.add(a["id"])
        if tag == "img":
            self.images.append(a.get("src", ""))
        if tag in ("link", "script") or (tag == "img" and not a.get("src", "").startswith(
                "data:")):
            self.external.append((tag, a))
        if tag == "tr":
            self._row = {"attrs": a, "cells": []}
        if tag in ("td", "th") and self._row is not None:
            self._cell = []
        if tag == "pre":
            self._pre = (a.get("class", ""), [])
        if tag == "p" and "data-verdict" in a:
            self.verdicts.append(a)

    def handle_endtag(self, tag):
        if tag in ("td", "th") and self._cell is not None:
            self._row["cells"].append("".join(self._cell).strip())
            self._cell = None
        if tag == "tr" and self._row is not None:
            self.rows.append(self._row)
            self._row = None
        if tag == "pre" and self._pre is not None:
            self.pre[self._pre[0]] = "".join(self._pre[1])
            self._pre = None

    def handle_data(self, data):
        if self._cell is not None:
            self._cell.append(data)
        if self._pre is not None:
            self._pre[1].append(data)


@pytest.fixture(scope="module")
def report(smoke_run, tmp_path_factory):
    import shutil

    from diagnostics.report import build_report

    run_dir = tmp_path_factory.mktemp("report") / "run"
    shutil.copytree(smoke_run, run_dir)
    path = build_report(run_dir, scene_index=1, seed=0)
    page = _Page()
    text = path.read_text(encoding="utf-8")
    page.feed(text)
    page.close()
    return run_dir, path, text, page


@pytest.mark.slow
def test_report_location_and_self_contained(report):
    run_dir, path, text, page = report
    assert path == run_dir / "report.html"
    assert text.startswith("<!DOCTYPE html>") and text.rstrip().endswith("</html>")
    assert not [p for p in run_dir.iterdir() if p.name.endswith(".tmp")]
    assert page.external == []  # no stylesheet, script or image outside the file
    assert "http://" not in text and "https://" not in text


@pytest.mark.slow
def test_table_ii_rows_match_metrics(report):
    from diagnostics.report import PAPER_TABLE_II

    run_dir, _, _, page = report
    heldout = json.loads((run_dir / "metrics.json").read_text())["heldout"]
    rows = {r["attrs"]["data-proposal"]: r for r in page.rows if "data-proposal" in r["attrs"]}
    assert set(rows) == {"uniform", "p0", "p1", "p2"} == set(heldout)
    for name, row in rows.items():
        cells = row["cells"]
        assert cells[0] == name
        # Printed with two decimals: within half a unit of the last digit.
        assert abs(float(cells[1]) - 100 * heldout[name]["gsr"]) <= 0.005 + 1e-9
        assert int(cells[3]) == sum(heldout[name]["reasons"])
        assert int(cells[4]) == len(heldout[name]["per_scene_success"])
        assert float(cells[5]) == PAPER_TABLE_II[name]


@pytest.mark.slow
def test_embedded_pngs_decode(report):
    import matplotlib.image

    _, _, _, page = report
    pngs = [s for s in page.images if s.startswith("data:image/png;base64,")]
    assert len(pngs) >= 4
    for src in pngs:
        raw = base64.b64decode(src.split(",", 1)[1], validate=True)
        assert raw[:8] == b"\x89PNG\r\n\x1a\n"
        img = matplotlib.image.imread(io.BytesIO(raw), format="png")
        assert img.ndim == 3 and min(img.shape[:2]) > 100
        assert np.ptp(img[..., :3]) > 0  # not a blank canvas


@pytest.mark.slow
def test_coverage_section_per_round_agrees_with_calibration(report):
    run_dir, _, _, page = report
    calib = json.loads((run_dir / "calibration.json").read_text())
    assert set(calib["rounds"]) == {"0", "1"}
    verdicts = {v["data-round"]: v["data-verdict"] for v in page.verdicts}
    assert set(verdicts) == {"0", "1"}
    for t, entry in calib["rounds"].items():
        assert f"coverage-round-{t}" in page.ids
        if entry["n_truths"] == 0:
            assert verdicts[t] == "not estimated" and entry["variants"] == {}
            continue
        assert set(entry["variants"]) == {"ensemble", "member-0", "member-1"}
        area = entry["variants"]["ensemble"]["summary"]["area"]
        assert verdicts[t] == ("conservative" if area > 0 else
                               "overconfident" if area < 0 else "calibrated")
        for v in entry["variants"].values():
            cov = np.asarray(v["coverage"])
            assert (np.diff(cov) >= 0).all() and cov[0] == 0 and cov[-1] == 1
    heldout = json.loads((run_dir / "metrics.json").read_text())["heldout"]
    for t, entry in calib["rounds"].items():
        assert entry["heldout_successes"] == heldout[f"p{t}"]["reasons"][0]
        successes = entry["heldout_successes"]
        assert min(1, successes) <= entry["n_truths"] <= min(successes,
                                                             calib["settings"]["n_truths"])


@pytest.mark.slow
def test_config_versions_and_mcmc_tables(report):
    run_dir, _, text, page = report
    assert json.loads(page.pre["config"]) == json.loads((run_dir / "config.json").read_text())
    versions = {r["cells"][0]: r["cells"][1] for r in page.rows if len(r["cells"]) == 2}
    assert versions["torch"] == torch.__version__
    for name in ("python", "pyro", "sbi-grasp", "pybullet"):
        assert versions[name]
    assert 'class="dataframe arviz-summary"' in text
    assert "r_hat" in text and "ess_bulk" in text
    assert "x[0]" in text and "q_orientation[approach_angle]" in text
    assert "divergent" in text


@pytest.mark.slow
def test_calibration_json_round_trips(report):
    from diagnostics.calibration import calibration

    run_dir, _, _, _ = report
    path = run_dir / "calibration.json"
    stored = json.loads(path.read_text())
    before = path.stat().st_mtime_ns
    again = calibration(run_dir, seed=0)  # the report's settings: reused, not recomputed
    assert again == stored
    assert path.stat().st_mtime_ns == before
    only = calibration(run_dir, rounds=[1], seed=0)
    assert set(only["rounds"]) == {"1"} and only["rounds"]["1"] == stored["rounds"]["1"]


@pytest.mark.slow
def test_bad_arguments(report, tmp_path):
    from diagnostics.calibration import calibration
    from diagnostics.report import build_report

    run_dir, _, _, _ = report
    with pytest.raises(ValueError, match="scene_index 99"):
        build_report(run_dir, tmp_path / "r.html", scene_index=99)
    with pytest.raises(TypeError, match="scene_index"):
        build_report(run_dir, tmp_path / "r.html", scene_index=1.5)
    with pytest.raises(FileNotFoundError, match="not an SNRE run"):
        build_report(tmp_path)
    with pytest.raises(ValueError, match=r"rounds \[5\]"):
        calibration(run_dir, rounds=[5])
    assert not (tmp_path / "r.html").exists()
