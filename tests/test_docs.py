"""The documentation site: built as ``make docs`` builds it (Sphinx, warnings as errors), a page
titled for every registered environment with its picture, the observation, API and CLI pages, no
broken local link, a real browser rendering it, and the tutorials' commands running as written."""

from __future__ import annotations

import html.parser
import os
import re
import shutil
import subprocess
import sys
from pathlib import Path
from urllib.parse import unquote, urlparse

import pytest

from crop_marl.gridworld.registry import names

ROOT = Path(__file__).resolve().parent.parent
DOCS = ROOT / "docs"
pytestmark = pytest.mark.slow


def _needs(module: str) -> None:
    import importlib.util

    if importlib.util.find_spec(module) is None:
        pytest.skip(f"{module} not installed (pip install 'crop-marl[docs]')")


@pytest.fixture(scope="module")
def site(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """The site built into a temporary folder by the Makefile's own command."""
    for module in ("sphinx", "furo", "myst_parser", "PIL"):
        _needs(module)
    out = tmp_path_factory.mktemp("site")
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    done = subprocess.run(
        [sys.executable, "-m", "sphinx", "-W", "--keep-going", "-q", "-b", "html"]
        + ["-d", str(out / ".doctrees"), str(DOCS), str(out)],
        capture_output=True,
        text=True,
        env=env,
        timeout=900,
    )
    assert done.returncode == 0, done.stderr[-5000:]
    return out


class _Page(html.parser.HTMLParser):
    """A page's title, its first <h1> and every local href/src."""

    def __init__(self) -> None:
        super().__init__()
        self.title = self.h1 = ""
        self.links: list[str] = []
        self.images: list[str] = []
        self._in: str | None = None

    def handle_starttag(self, tag: str, attrs: list[tuple[str, str | None]]) -> None:
        values = dict(attrs)
        if tag in ("title", "h1") and not (tag == "h1" and self.h1):
            self._in = tag
        for key in ("href", "src"):
            value = values.get(key)
            if value and not urlparse(value).scheme and not value.startswith(("#", "//")):
                self.links.append(value)
        if tag == "img" and values.get("src"):
            self.images.append(str(values["src"]))

    def handle_data(self, data: str) -> None:
        if self._in == "title":
            self.title += data
        elif self._in == "h1":
            self.h1 += data

    def handle_endtag(self, tag: str) -> None:
        if tag == self._in:
            self._in = None


def _parse(path: Path) -> _Page:
    page = _Page()
    page.feed(path.read_text(encoding="utf-8"))
    return page


def test_a_page_titled_for_every_registered_env_with_its_picture(site: Path) -> None:
    for name in names():
        path = site / "envs" / f"{name}.html"
        assert path.is_file(), f"no page for {name}"
        page = _parse(path)
        assert page.h1.replace("¶", "").strip() == name
        assert page.title.startswith(name)
        pictures = [src for src in page.images if f"env_{name}." in src]
        assert pictures, f"{name}: no picture"
        assert (path.parent / pictures[0]).resolve().stat().st_size > 200
    index = (site / "envs" / "index.html").read_text()
    assert all(f'href="{name}.html"' in index for name in names())


def test_env_pages_hold_the_facts_of_the_registry(site: Path) -> None:
    text = (site / "envs" / "Mazes7.html").read_text()
    for fact in ("100 (13 distinct)", "39.36", "crop_marl/Mazes7-v0", "layout_index", "max_cycles"):
        assert fact in text, fact
    two = (site / "envs" / "HoleyGrid_2a.html").read_text()
    assert "agent_1" in two and "several agents" in two
    family = (site / "envs" / "Mazes.html").read_text()
    for size in (7, 11, 15, 21, 31):
        assert f"family_Mazes_{size}.png" in family


def test_observation_api_cli_and_tutorial_pages(site: Path) -> None:
    for obs in ("full", "radius", "action", "object", "rad"):
        page = _parse(site / "observations" / f"{obs}.html")
        assert page.images and "Parameters" in (site / "observations" / f"{obs}.html").read_text()
    assert "Ties" in (site / "observations" / "object.html").read_text()
    api = (site / "api.html").read_text()
    for anchor in (
        "crop_marl.parallel_env",
        "crop_marl.env",
        "crop_marl.rl.vec.make_vec_env",
        "crop_marl.GridParallelEnv.state",
        "crop_marl.Radius",
        "crop_marl.Object",
        "crop_marl.rl.config.RunConfig",
    ):
        assert f'id="{anchor}"' in api, anchor
    cli = (site / "cli.html").read_text()
    for command in ("crop-marl envs", "crop-marl train", "crop-marl sweep", "crop-marl report"):
        assert command in cli
    for tutorial in ("gymnasium_sb3", "pettingzoo_supersuit", "marl_libraries", "sweeps", "paper"):
        assert (site / "tutorials" / f"{tutorial}.html").is_file()
    front = (site / "index.html").read_text()
    assert "radius_policy.gif" in front and "The headline result" in front


def test_no_broken_local_links(site: Path) -> None:
    broken = []
    for path in site.rglob("*.html"):
        for link in _parse(path).links:
            target = unquote(urlparse(link).path)
            if not target:
                continue
            resolved = (path.parent / target).resolve()
            if not resolved.exists():
                broken.append(f"{path.relative_to(site)} -> {link}")
    assert not broken, "\n".join(broken[:40])


def _chromium() -> str | None:
    return shutil.which("chromium") or shutil.which("chromium-browser")


@pytest.mark.skipif(_chromium() is None, reason="chromium not installed (CI installs it)")
@pytest.mark.parametrize("page", ["index.html", "envs/HoleyGrid.html"])
def test_a_real_browser_renders_the_pages(site: Path, page: str, tmp_path: Path) -> None:
    from PIL import Image

    url = (site / page).as_uri()
    flags = ["--headless", "--no-sandbox", "--disable-gpu", "--hide-scrollbars"]
    shot = tmp_path / "shot.png"
    browser = str(_chromium())
    env = {**os.environ, "HOME": str(tmp_path)}  # the profile goes there, not to ~
    done = subprocess.run(
        [browser, *flags, "--window-size=1200,900", f"--screenshot={shot}", url],
        capture_output=True,
        timeout=120,
        env=env,
    )
    assert done.returncode == 0 and shot.is_file(), done.stderr[-2000:]
    dom = subprocess.run(
        [browser, *flags, "--dump-dom", url], capture_output=True, text=True, timeout=120, env=env
    ).stdout
    expected = "crop_marl" if page == "index.html" else "HoleyGrid"
    assert re.search(rf"<title>{expected}[^<]*</title>", dom), dom[:500]
    image = Image.open(shot).convert("RGB")
    assert image.size == (1200, 900)
    colours = image.getcolors(maxcolors=1_000_000) or []
    assert len(colours) > 50  # text, the sidebar, the picture: not a blank page
    commonest = max(count for count, _ in colours)
    assert commonest < 0.97 * image.size[0] * image.size[1]


def _crop_marl(*argv: str, cwd: Path) -> str:
    done = subprocess.run(
        [sys.executable, "-m", "crop_marl", *argv],
        capture_output=True,
        text=True,
        cwd=cwd,
        env={**os.environ, "PYTHONPATH": str(ROOT)},
        timeout=900,
    )
    assert done.returncode == 0, done.stderr[-3000:]
    return done.stdout + done.stderr


def _commands(tutorial: str) -> list[list[str]]:
    """The ``crop-marl`` lines of a tutorial's bash blocks, as argument lists."""
    text = (DOCS / "tutorials" / tutorial).read_text()
    blocks = re.findall(r"```bash\n(.*?)```", text, re.S)
    lines = [line.split("#")[0].split() for block in blocks for line in block.splitlines()]
    return [line[1:] for line in lines if line and line[0] == "crop-marl"]


def test_the_sweep_tutorial_runs_as_written(tmp_path: Path) -> None:
    _needs("stable_baselines3")
    commands = _commands("sweeps.md")
    assert [c[0] for c in commands] == ["sweep", "report"]
    for command in commands:
        _crop_marl(*command, cwd=tmp_path)
    report = (tmp_path / "reports" / "tiny" / "report.md").read_text()
    assert "HoleyGrid" in report and "radius" in report.lower()


def test_the_paper_tutorials_dry_run_lists_the_176_runs(tmp_path: Path) -> None:
    _needs("stable_baselines3")
    (dry,) = [c for c in _commands("paper.md") if "--dry-run" in c]
    out = _crop_marl(*dry, cwd=tmp_path)
    assert "176 runs, 0 finished" in out
    assert not (tmp_path / "runs").exists() or not any((tmp_path / "runs").rglob("done"))


@pytest.mark.parametrize("tutorial", sorted(p.name for p in (DOCS / "tutorials").glob("*.md")))
def test_tutorials_include_only_files_that_exist(tutorial: str) -> None:
    text = (DOCS / "tutorials" / tutorial).read_text()
    for include in re.findall(r"```\{literalinclude\} (\S+)", text):
        assert (DOCS / "tutorials" / include).resolve().is_file(), include
