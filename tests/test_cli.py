"""The ``crop-marl`` command line: help, clear errors for bad input, and each command for real."""

from __future__ import annotations

import argparse
import re
import subprocess
import sys
from pathlib import Path

import pytest

from crop_marl.argtypes import positive_int
from crop_marl.cli import build_parser, main
from crop_marl.rl.rundir import is_finished

PNG = b"\x89PNG\r\n\x1a\n"


@pytest.fixture(autouse=True)
def _wide_console(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv("COLUMNS", "200")  # tables: no folded cells in captured output


def run(argv: list[str], capsys: pytest.CaptureFixture[str]) -> tuple[int, str, str]:
    """(exit code, stdout, stderr) of ``crop-marl argv``, argparse's own exits included."""
    try:
        code = main(argv)
    except SystemExit as exit_:
        code = exit_.code if isinstance(exit_.code, int) else 1
    out, err = capsys.readouterr()
    return code, out, err


def table_rows(out: str) -> dict[str, list[str]]:
    """The body rows of a table (crop_marl.tables, unfolded): first cell -> the other cells."""
    lines = out.splitlines()
    body = lines[next(i for i, ln in enumerate(lines) if ln.startswith("---")) + 1 :]
    rows = {}
    for line in body:
        cells = re.split(r"\s{2,}", line.strip())
        rows[cells[0]] = cells[1:]
    return rows


def subcommands() -> list[str]:
    parser = build_parser()
    action = next(a for a in parser._actions if isinstance(a, argparse._SubParsersAction))
    return sorted(action.choices)


def test_console_script_help() -> None:
    script = Path(sys.executable).with_name("crop-marl")
    done = subprocess.run([str(script), "--help"], capture_output=True, text=True, timeout=60)
    assert done.returncode == 0, done.stderr
    for command in ("envs", "render", "train", "evaluate", "demo"):
        assert command in done.stdout


@pytest.mark.parametrize("command", subcommands())
def test_every_subcommand_has_help(command: str, capsys: pytest.CaptureFixture[str]) -> None:
    code, out, _ = run([command, "--help"], capsys)
    assert code == 0 and f"crop-marl {command}" in out


@pytest.mark.parametrize("text, value", [("200000", 200000), ("200_000", 200000), ("2e5", 200000)])
def test_positive_int_reads_the_forms_a_step_budget_is_written_in(text: str, value: int) -> None:
    assert positive_int(text) == value


def test_no_command_is_an_error(capsys: pytest.CaptureFixture[str]) -> None:
    code, _, err = run([], capsys)
    assert code == 2 and "COMMAND" in err


@pytest.mark.parametrize(
    "argv, message",
    [
        (["train", "--env", "Nope"], "unknown environment 'Nope'"),
        (["render", "Nope", "--out", "x.png"], "unknown environment 'Nope'"),
        (["train", "--observation", "radius:rho=-1"], "argument --observation: rho must be"),
        (["train", "--observation", "nosuch"], "argument --observation: unknown observation type"),
        (["render", "HoleyGrid", "--out", "x.png", "--observation", "nosuch"], "--observation"),
        (["train", "--steps", "0"], "argument --steps: expected a positive integer, got '0'"),
        (["train", "--steps", "many"], "argument --steps: expected a positive integer"),
        (["train", "--n-envs", "-2"], "argument --n-envs: expected a positive integer"),
        (["train", "--steps", "1.5"], "argument --steps: expected a positive integer, got '1.5'"),
        (["train", "--steps", "inf"], "argument --steps: expected a positive integer, got 'inf'"),
        (
            ["sweep", "x.toml", "--out", "o", "--seeds", "0"],
            "argument --seeds: expected a positive",
        ),
        (["sweep", "x.toml", "--out", "o", "--steps-scale", "inf"], "expected a number > 0"),
        (["train", "--algo", "dqn"], "argument --algo: invalid choice: 'dqn'"),
        (["train", "--eval-env", "HoleyGrid:foo=1"], "eval env 'HoleyGrid:foo=1'"),
        (["train", "--eval-env", "HoleyGrid:n_agents=x"], "options are n_agents=N"),
        (["train", "--eval-env", "Nope"], "unknown environment 'Nope'"),
        (["evaluate", "no/such/run", "--env", "HoleyGrid"], "is not a finished run"),
        (["evaluate", "no/such/run"], "the following arguments are required: --env"),
    ],
)
def test_bad_input_exits_2_naming_the_problem(
    argv: list[str],
    message: str,
    tmp_path: Path,
    capsys: pytest.CaptureFixture[str],
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    monkeypatch.chdir(tmp_path)  # nothing may be written; if it is, it lands here
    code, _, err = run(argv, capsys)
    assert code == 2, err
    assert message in err
    assert "Traceback" not in err
    assert not list(tmp_path.iterdir())


def test_envs_lists_the_registry(capsys: pytest.CaptureFixture[str]) -> None:
    code, out, _ = run(["envs"], capsys)
    assert code == 0
    for name in ("HoleyGrid", "HoleyGridShift", "Maze7", "Mazes7"):
        assert name in out


@pytest.mark.parametrize(
    "argv",
    [
        ["HoleyGrid"],
        ["HoleyGrid", "--observation", "radius"],
        ["Mazes7"],
        ["Mazes7", "--ansi"],  # a pool's mosaic with the drawn episode's maze as text
        ["HoleyGrid_2a", "--observation", "object", "--ansi"],
    ],
    ids=["holey", "radius", "pool", "pool-ansi", "two-agents-object"],
)
def test_render_writes_a_png(
    argv: list[str], tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    out = tmp_path / "pictures" / "x.png"
    code, stdout, err = run(["render", *argv, "--out", str(out)], capsys)
    assert code == 0, err
    assert out.read_bytes().startswith(PNG) and "wrote" in stdout


def test_train_then_evaluate(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    argv = [
        "train",
        "--env",
        "HoleyGrid",
        "--observation",
        "radius",
        "--steps",
        "4096",  # one rollout of SB3's 2,048 steps on 2 copies: a smaller budget is refused
        "--eval-every",
        "1024",
        "--n-envs",
        "2",
        "--out",
        str(tmp_path),
        "--no-progress",
    ]
    code, out, err = run(argv, capsys)
    assert code == 0, err
    run_dir = tmp_path / "HoleyGrid__radius-ppo__s0"
    assert is_finished(run_dir)
    assert {p.name for p in run_dir.iterdir()} >= {"config.json", "metrics.csv", "model.zip"}
    for label in ("validation", "HoleyGridShift", "HoleyGridTarget"):
        assert label in out

    # a second call finds the run finished and leaves it alone
    done = (run_dir / "done").read_text()
    code, out, _ = run(argv, capsys)
    assert code == 0 and (run_dir / "done").read_text() == done

    code, out, err = run(
        ["evaluate", str(run_dir), "--env", "HoleyGridShift", "--env", "HoleyGrid:n_agents=2"],
        capsys,
    )
    assert code == 0, err
    rows = table_rows(out)
    assert rows["HoleyGridShift"][0] == "1"  # the holey protocol: one greedy episode
    assert len(rows["HoleyGrid:n_agents=2"][2].split()) == 2  # a return per agent
    assert len(rows["HoleyGridShift"][2].split()) == 1

    # Radius is size-independent: the run plays Maze11 too, here 3 of its episodes
    code, out, err = run(["evaluate", str(run_dir), "--env", "Maze11", "--episodes", "3"], capsys)
    assert code == 0, err
    assert table_rows(out)["Maze11"][0] == "3"


def test_evaluate_a_full_run_on_another_size_is_a_clear_error(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    argv = [
        "train",
        "--observation",
        "full",
        "--steps",
        "64",
        "--eval-every",
        "64",
        "--n-envs",
        "1",
        "--hyperparams",
        '{"n_steps": 64}',
        "--eval-env",
        "HoleyGridShift",
        "--out",
        str(tmp_path / "full"),
        "--exact-out",
        "--no-progress",
    ]
    code, _, err = run(argv, capsys)
    assert code == 0, err
    code, _, err = run(["evaluate", str(tmp_path / "full"), "--env", "Maze11"], capsys)
    assert code == 2 and "observation shape (11, 11) != the policy's (7, 9)" in err


# --- polish: version, python -m, folding tables, bundled specs, extras ------------------------


def test_version(capsys: pytest.CaptureFixture[str]) -> None:
    from crop_marl import __version__

    code, out, _ = run(["--version"], capsys)
    assert code == 0 and out.strip() == f"crop-marl {__version__}"


def test_python_dash_m_runs_the_command_line() -> None:
    done = subprocess.run(
        [sys.executable, "-m", "crop_marl", "--version"], capture_output=True, text=True, timeout=60
    )
    assert done.returncode == 0 and done.stdout.startswith("crop-marl ")


@pytest.mark.parametrize("columns", [40, 60, 80, 120])
def test_envs_table_folds_at_word_boundaries_keeping_names_and_numbers_whole(
    columns: int, monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]
) -> None:
    from crop_marl.gridworld.registry import get_spec, names

    monkeypatch.setenv("COLUMNS", str(columns))
    code, out, _ = run(["envs"], capsys)
    assert code == 0
    lines = out.splitlines()
    assert max(len(line) for line in lines) <= columns
    words = {w.rstrip(",") for line in lines for w in line.split()}
    assert set(names()) <= words  # no name cut
    optimal = {f"{get_spec(n).optimal_return:g}" for n in names() if n != "Mazes"}
    assert optimal <= words  # no number cut (39.36 was once 39.3/6)
    assert "…" not in out


def test_evaluate_table_fits_80_columns(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]
) -> None:
    argv = ["train", "--observation", "radius", "--steps", "64", "--eval-every", "64"]
    argv += ["--n-envs", "1", "--hyperparams", '{"n_steps": 64}', "--eval-env", "HoleyGrid"]
    assert (
        run([*argv, "--out", str(tmp_path / "r"), "--exact-out", "--no-progress"], capsys)[0] == 0
    )
    monkeypatch.setenv("COLUMNS", "80")
    code, out, _ = run(
        ["evaluate", str(tmp_path / "r"), "--env", "HoleyGridShift2_4a:n_agents=4"], capsys
    )
    assert code == 0 and max(len(line) for line in out.splitlines()) <= 80
    assert "HoleyGridShift2_4a:n_agents=4" in out.replace("\n", "").replace(" ", "")


def test_sweep_finds_a_bundled_spec_by_name(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    code, _, err = run(["sweep", "tiny", "--out", str(tmp_path / "s"), "--dry-run"], capsys)
    assert code == 0, err
    assert "sweep tiny" in err and "HoleyGrid__radius-ppo__s0" in err
    code, _, err = run(["sweep", "nosuch", "--out", str(tmp_path / "s"), "--dry-run"], capsys)
    assert code == 2
    assert "'nosuch' is neither a file nor a bundled spec (bundled: " in err and "paper" in err


def test_bundled_specs_are_the_examples_specs() -> None:
    from crop_marl.experiments.sweep_spec import bundled_specs, load_spec, resolve_spec

    root = Path(__file__).resolve().parent.parent
    assert bundled_specs() == sorted(p.stem for p in (root / "examples" / "specs").glob("*.toml"))
    assert resolve_spec("paper").name == "paper.toml"
    assert load_spec("paper").name == load_spec(root / "examples" / "specs" / "paper.toml").name


@pytest.mark.parametrize(
    ("argv", "line"),
    [
        (
            ["train", "--steps", "64"],
            "crop-marl train needs the training extra: pip install 'crop-marl[train]'",
        ),
        (
            ["play", "HoleyGrid"],
            "crop-marl play needs the human extra: pip install 'crop-marl[human]'",
        ),
    ],
)
def test_a_command_without_its_extra_says_which_in_one_line(argv: list[str], line: str) -> None:
    # the modules the extra brings, made unimportable in a fresh interpreter
    code = (
        "import sys\n"
        "for m in ('torch', 'stable_baselines3', 'supersuit', 'scipy', 'pygame'):\n"
        "    sys.modules[m] = None\n"
        "from crop_marl.cli import main\n"
        f"sys.exit(main({argv!r}))\n"
    )
    done = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert done.returncode == 1
    assert done.stderr.strip() == line


def test_missing_extra_maps_modules_to_extras() -> None:
    from crop_marl.cli import missing_extra

    err = ModuleNotFoundError("No module named 'imageio_ffmpeg'", name="imageio_ffmpeg")
    assert missing_extra("evaluate", err) == (
        "crop-marl evaluate needs the video extra: pip install 'crop-marl[video]'"
    )
    assert missing_extra("train", ModuleNotFoundError("x", name="not_an_extra")) is None
