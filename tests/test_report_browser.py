"""report.html in a real headless Chromium (Debian's package): the page opens and every image decodes.

Skipped, with the reason, only when no chromium binary is installed (`make install` installs it).
"""

from __future__ import annotations

import re
import shutil
import subprocess

import numpy as np
import pytest
from PIL import Image
from test_report import make_report

CHROMIUM = shutil.which("chromium") or shutil.which("chromium-browser")
pytestmark = pytest.mark.skipif(
    CHROMIUM is None, reason="chromium is not installed (make install runs apt-get install chromium)"
)
FLAGS = [
    "--headless",
    "--no-sandbox",
    "--disable-gpu",
    "--disable-background-networking",
    "--disable-component-update",
    "--disable-sync",
    "--no-first-run",
]
# Marks each <img> once the page has loaded: decoded = complete with a natural width.
PROBE = """<script>window.addEventListener('load', () => {
  for (const img of document.images) img.dataset.decoded = (img.complete && img.naturalWidth > 0) ? 'yes' : 'no';
  document.body.dataset.probe = 'done';
});</script>"""


def chromium(tmp_path, *args: str) -> subprocess.CompletedProcess:
    profile = tmp_path / f"profile{len(list(tmp_path.glob('profile*')))}"
    cmd = [CHROMIUM, *FLAGS, f"--user-data-dir={profile}", *args]
    return subprocess.run(cmd, capture_output=True, text=True, timeout=120)


@pytest.fixture(scope="module")
def report(tmp_path_factory):
    return make_report(tmp_path_factory.mktemp("browser") / "run")


def test_every_image_decodes_in_chromium(report, tmp_path):
    probed = tmp_path / "probed.html"
    probed.write_text(report.read_text().replace("</body>", PROBE + "</body>"))
    out = chromium(tmp_path, "--virtual-time-budget=10000", "--dump-dom", probed.as_uri())
    assert out.returncode == 0, out.stderr[-2000:]
    dom = out.stdout
    assert 'data-probe="done"' in dom, dom[:500]
    imgs = re.findall(r"<img\b[^>]*>", dom)
    assert len(imgs) == 4  # the loss plot and three animations
    assert all('data-decoded="yes"' in tag for tag in imgs), [t[:80] for t in imgs if 'data-decoded="yes"' not in t]


def test_screenshot_shows_the_page(report, tmp_path):
    shot = tmp_path / "shot.png"
    out = chromium(tmp_path, "--window-size=1000,2400", "--hide-scrollbars", f"--screenshot={shot}", report.as_uri())
    assert out.returncode == 0 and shot.is_file(), out.stderr[-2000:]
    img = np.asarray(Image.open(shot).convert("RGB"))
    assert img.shape[:2] == (2400, 1000)  # tall enough for the metrics, every stage's curve and the samples
    # not blank: text, the plot and the animations' colours (the squares' orange, the scene's dark blue)
    assert img.std() > 20 and len(np.unique(img.reshape(-1, 3), axis=0)) > 50
    orange = np.all(np.abs(img.astype(int) - (230, 180, 40)) < 30, axis=-1)
    assert orange.sum() > 200
