"""The docs site builds with mkdocs --strict; it documents every public module and shows every figure."""

import os
import re
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).parent.parent
PKG = ROOT / "src" / "safefilter"


def public_modules() -> set[str]:
    """safefilter's top-level modules and subpackages, private ones (_name) excluded."""
    mods = {p.stem for p in PKG.glob("*.py") if not p.stem.startswith("_")}
    mods |= {p.parent.name for p in PKG.glob("*/__init__.py")}
    return {f"safefilter.{m}" for m in mods}


def test_every_public_module_has_an_api_page():
    api = "\n".join(p.read_text() for p in (ROOT / "docs" / "api").glob("*.md"))
    documented = set(re.findall(r"^::: (\S+)", api, re.M))
    assert public_modules() <= documented, public_modules() - documented
    nav = (ROOT / "mkdocs.yml").read_text()
    for page in (ROOT / "docs" / "api").glob("*.md"):
        assert f"api/{page.name}" in nav, page.name


def test_gallery_shows_every_figure_with_its_command():
    gallery = (ROOT / "docs" / "gallery.md").read_text()
    figures = sorted(p.name for p in (ROOT / "docs" / "figures").glob("*.png"))
    assert figures
    for name in figures:
        assert f"(figures/{name})" in gallery, name
        after = gallery.split(f"(figures/{name})", 1)[1]
        assert "```sh\n" in after.split("![", 1)[0], f"no command after {name}"


def test_mkdocs_build_strict(tmp_path):
    env = {**os.environ, "PYTHONPATH": str(ROOT / "src"), "NO_MKDOCS_2_WARNING": "1"}
    site = tmp_path / "site"
    r = subprocess.run([sys.executable, "-m", "mkdocs", "build", "--strict", "--site-dir", str(site)],
                       cwd=ROOT, env=env, capture_output=True, text=True, timeout=600)
    assert r.returncode == 0, r.stdout[-3000:] + r.stderr[-3000:]
    page = (site / "api" / "gym" / "index.html").read_text()
    assert "SafetyWrapper" in page and "state_fn" in page  # rendered from the docstrings
    assert "ImplicitFilter" in (site / "api" / "filters" / "index.html").read_text()
    assert (site / "tutorial" / "index.html").exists() and (site / "figures" / "tutorial_robot.png").exists()
