"""The docs: a README of at most 300 lines, relative links that resolve, and every command the
README shows run by a named test or by CI (``.ci/run``). Reads files only: no recipe runs here."""

import re
import shlex
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
README = ROOT / "README.md"
CI_SCRIPT = ROOT / ".ci" / "run"
PAGES = [README, ROOT / "CONTRIBUTING.md", ROOT / "CHANGELOG.md", *sorted((ROOT / "docs").glob("*.md"))]

CI = ".ci/run"  # the command is a line of .ci/run, which runs it as written
# Every command in the README's shell code blocks -> what runs it: CI, or tests ("file::function").
# A full-size command is covered by the tests running the same recipe, script or options at a small
# size (a smoke preset, --small). A command added to the README needs an entry here.
COVERED = {
    "python3 -m venv .venv": CI,
    ". .venv/bin/activate": CI,
    "pip install torch==2.13.0": CI,
    'pip install -e ".[test]"': CI,
    "python -m pytest -q": CI,
    "python -m pytest -q -m crash -s": CI,
    "python recipes/intersad_t.py preset=smoke run_dir=/tmp/smoke": (
        "tests/test_recipes.py::test_intersad_t_smoke",),
    "python recipes/intersad_r.py preset=smoke run_dir=/tmp/smoke_r": (
        "tests/test_recipes.py::test_intersad_r_smoke",),
    "python recipes/intersad_t.py": (
        "tests/test_recipes.py::test_intersad_t_smoke",
        "tests/test_reliability.py::test_the_shipped_configs_pass_validation"),
    "python recipes/intersad_r.py": (
        "tests/test_recipes.py::test_intersad_r_smoke",
        "tests/test_reliability.py::test_the_shipped_configs_pass_validation"),
    "python recipes/intersad_t.py body=path/to/robot.xml env.control_timestep=0.02 "
    "'env.defect=[{kind: geom, field: density, names: [forearm], scale: 1.5}]'": (
        "tests/test_screening.py::test_a_user_body_and_defect_train_and_screen_from_files_only",),
    "python benchmarks/calibrate_proxy.py --body path/to/robot.xml --obs-noise 0.02 --control-timestep 0.02": (
        "tests/test_sensitivity.py::test_calibrate_proxy_reads_a_body_file_and_leaves_out_a_kind_it_lacks",),
    "intersad screen RUN_DIR/checkpoints/intersad_t/seed0/checkpoint.pt robots/": (
        "tests/test_screening.py::test_a_user_body_and_defect_train_and_screen_from_files_only",),
    "intersad screen RUN_DIR/checkpoints/intersad_t/seed0/checkpoint.pt fleet.yaml": (
        "tests/test_screening.py::test_a_user_body_and_defect_train_and_screen_from_files_only",
        "tests/test_bad_inputs.py::test_the_readmes_fleet_yaml_screens_as_printed"),
    "intersad screen RUN_DIR/checkpoints/intersad_t/seed0/checkpoint.pt fleet.yaml --diagnose": (
        "tests/test_screening.py::test_a_user_body_and_defect_train_and_screen_from_files_only",),
    "python recipes/score.py RUN_DIR/checkpoints/intersad_t/seed0/checkpoint.pt": (
        "tests/test_recipes.py::test_intersad_t_smoke",),
    "intersad --version": ("tests/test_library.py::test_version_is_the_installed_distribution_s",),
    "python examples/screen_my_robot.py --small": ("tests/test_library.py::test_example_screen_my_robot_runs_small",),
    "python examples/users_synthetic.py --small": ("tests/test_library.py::test_example_users_synthetic_runs_small",),
    # the headline tables' commands, at smoke size: several seeds (InterSAD-T, RS-selected), the paper
    # loop alone (no random probing, DDPG or ablations)
    "python recipes/intersad_t.py body=cheetah train.seeds=4 baselines.paper_loop=false baselines.ddpg=false": (
        "tests/test_recipes.py::test_intersad_t_smoke",
        "tests/test_reliability.py::test_a_run_killed_while_its_workers_score_leaves_no_process_behind_and_resumes_"
        "to_the_same_results"),
    "python recipes/intersad_t.py body=cheetah train.seeds=4 baselines.random=false baselines.ddpg=false "
    "'baselines.ablations=[]' search.generations=0 search.initial=2 search.elites=1 search.finalists=0": (
        "tests/test_recipes.py::test_encoder_swap_is_one_override",
        "tests/test_probe_search.py"),
    "python recipes/intersad_r.py env=virtualtaobao env.weights_dir=DIR train.seeds=4": (
        "tests/test_recipes.py::test_intersad_r_keeps_the_candidate_whose_reward_stands_out",
        "tests/test_users.py::test_virtualtaobao_structure_and_determinism"),
    "python recipes/intersad_r.py train.seeds=4": (
        "tests/test_recipes.py::test_an_intersad_r_seed_trains_as_it_would_alone",),
    "python recipes/intersad_r.py env=cheetah_reward train.seeds=4": (
        "tests/test_recipes.py::test_intersad_r_on_robots_adds_the_searched_probe",),
}
# An indented block after one of these lines is data, not commands (the fleet.yaml example, which
# tests/test_bad_inputs.py reads from the README as printed).
DATA_AFTER = ("where `fleet.yaml` is",)
SHELL = {"", "bash", "sh", "shell", "console"}


def code_blocks(text: str) -> list[tuple[str, list[str]]]:
    """``(language, lines)`` of every fenced block and every indented block of a markdown text; an
    indented block's language is ``data`` after a line of ``DATA_AFTER``, else ``""``."""
    blocks, lines, i = [], text.splitlines(), 0
    while i < len(lines):
        fence = re.match(r"^(`{3,}|~{3,})\s*([\w+-]*)", lines[i])
        if fence:
            end = next((j for j in range(i + 1, len(lines)) if lines[j].startswith(fence[1])), len(lines))
            blocks.append((fence[2].lower(), lines[i + 1:end]))
            i = end + 1
            continue
        before = lines[i - 1] if i else ""
        if lines[i].startswith("    ") and not before.strip():
            previous = next((x for x in reversed(lines[:i]) if x.strip()), "")
            if not re.match(r"^\s*([-*+]|\d+\.)\s", previous) and not previous.startswith("  "):
                end = i
                while end < len(lines) and (lines[end].startswith("    ") or not lines[end].strip()):
                    end += 1
                language = "data" if previous.strip().endswith(DATA_AFTER) else ""
                blocks.append((language, [x[4:] for x in lines[i:end] if x.strip()]))
                i = end
                continue
        i += 1
    return blocks


def normal(command: str) -> str:
    """A command without its comment, its words single-spaced (quoting as ``shlex`` reads it)."""
    return shlex.join(shlex.split(command, comments=True))


def commands(text: str) -> list[str]:
    """Every command of the shell code blocks: a line, or lines joined by a trailing backslash."""
    found = []
    for language, lines in code_blocks(text):
        if language not in SHELL:
            continue
        pending = ""
        for line in lines:
            pending += line.rstrip()
            if pending.endswith("\\"):
                pending = pending[:-1] + " "
                continue
            if normal(pending):
                found.append(normal(pending))
            pending = ""
    return found


def ci_lines() -> set[str]:
    return {normal(line) for line in CI_SCRIPT.read_text().splitlines() if normal(line)}


def test_the_readme_is_at_most_300_lines():
    assert len(README.read_text().splitlines()) <= 300


def test_every_readme_command_is_run_by_a_test_or_by_ci():
    covered = {normal(k): v for k, v in COVERED.items()}
    shown = commands(README.read_text())
    assert shown, "no commands found in README.md's code blocks"
    missing = [c for c in shown if c not in covered]
    assert not missing, f"README commands that no test or CI runs (add them to COVERED): {missing}"
    stale = [c for c in covered if c not in shown]
    assert not stale, f"COVERED entries the README no longer shows: {stale}"
    for command, runs in covered.items():
        if runs == CI:
            assert command in ci_lines(), f"{command!r}: not a line of {CI}"
            continue
        for test in runs:
            path, _, name = test.partition("::")
            assert (ROOT / path).is_file(), f"{command!r}: {path} does not exist"
            if name:
                assert re.search(rf"^def {re.escape(name)}\(", (ROOT / path).read_text(), re.M), (
                    f"{command!r}: no test {name} in {path}")


def test_the_ci_setup_and_test_lines_are_the_readmes():
    shown = set(commands(README.read_text()))
    ci = [normal(c) for c, runs in COVERED.items() if runs == CI]
    assert len(ci) == 6 and all(c in shown for c in ci) and all(c in ci_lines() for c in ci)


def slug(heading: str) -> str:
    """GitHub's anchor of a heading: lower case, punctuation dropped, spaces as hyphens."""
    text = re.sub(r"\[([^\]]*)\]\([^)]*\)", r"\1", heading.strip().lower())
    return re.sub(r"[^\w\- ]", "", text).replace(" ", "-")


def anchors(path: Path) -> set[str]:
    seen, out = {}, set()
    text = strip_code(path.read_text())
    for heading in re.findall(r"^#{1,6}\s+(.*?)\s*#*\s*$", text, re.M):
        base = slug(heading)
        n = seen.get(base, 0)
        out.add(base if n == 0 else f"{base}-{n}")
        seen[base] = n + 1
    return out


def strip_code(text: str) -> str:
    """The text without fenced code blocks and inline code (a link there is not a link)."""
    text = re.sub(r"^(`{3,}|~{3,}).*?^\1[^\n]*$", "", text, flags=re.M | re.S)
    return re.sub(r"`[^`\n]*`", "", text)


LINK = re.compile(r"!?\[[^\]]*\]\(\s*<?([^)\s>]+)>?(?:\s+\"[^\"]*\")?\s*\)")


@pytest.mark.parametrize("page", PAGES, ids=[str(p.relative_to(ROOT)) for p in PAGES])
def test_every_relative_link_points_to_an_existing_file(page):
    broken = []
    for target in LINK.findall(strip_code(page.read_text())):
        if re.match(r"^[a-z][a-z0-9+.-]*:", target):  # https:, mailto:
            continue
        file, _, anchor = target.partition("#")
        path = (page.parent / file).resolve() if file else page
        if not path.exists():
            broken.append(f"{target}: no file {path}")
        elif anchor and path.suffix == ".md" and anchor not in anchors(path):
            broken.append(f"{target}: no heading #{anchor} in {path.name}")
    assert not broken, broken


@pytest.mark.parametrize("page", PAGES, ids=[str(p.relative_to(ROOT)) for p in PAGES])
def test_the_docs_cite_only_what_a_user_has(page):
    text = page.read_text()
    assert "../shared/" not in text and "DESIGN.md" not in text
