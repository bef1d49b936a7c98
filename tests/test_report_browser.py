"""report.html rendered by a real browser (headless Chromium, Debian's `chromium` package): not blank."""

import json
import shutil
import subprocess

import cv2
import numpy as np
import pytest
from recipes import eval_config
from test_eval_omni3d import perturbed_omni3d

from moca3d_cli.stages.eval.evaluate import run_eval


@pytest.mark.slow
def test_report_renders_in_headless_chromium(small_pipeline, tmp_path):
    browser = shutil.which("chromium") or shutil.which("chromium-browser")
    if browser is None:
        pytest.skip("no chromium on PATH (apt-get install -y chromium)")
    pred = tmp_path / "peer.json"
    pred.write_text(json.dumps(perturbed_omni3d(small_pipeline.prepared)[0]))
    run_eval(eval_config(), small_pipeline.prepared, tmp_path / "eval", predictions=pred)
    shot = tmp_path / "shot.png"
    run = subprocess.run([browser, "--headless", "--no-sandbox", "--disable-gpu", "--hide-scrollbars",
                          f"--screenshot={shot}", "--window-size=1200,1600",
                          (tmp_path / "eval" / "report.html").as_uri()],
                         capture_output=True, text=True, timeout=120)
    assert shot.is_file(), run.stderr[-2000:]
    image = cv2.imread(str(shot))
    assert image is not None and image.shape[:2] == (1600, 1200)
    not_white = (image < 235).any(axis=2)
    assert not_white.mean() > 0.02, "the page rendered (almost) blank"
    assert float(image.std()) > 10.0
    # the inlined plots and overlays are drawn: many distinct colours, not only text
    assert len(np.unique(image.reshape(-1, 3) // 16, axis=0)) > 50
