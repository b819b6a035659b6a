"""The README opens with the two fresh-machine commands, and CI runs the second one verbatim."""

from pathlib import Path

REPO = Path(__file__).resolve().parents[1]


def readme_commands() -> list[str]:
    text = (REPO / "README.md").read_text()
    block = text.split("```bash\n", 1)[1].split("```", 1)[0]
    return [ln for ln in block.splitlines() if ln.strip()]


def test_two_commands_demo_then_tests():
    cmds = readme_commands()
    assert len(cmds) == 2
    assert cmds[0].endswith("ride demo") and "pytest" in cmds[1]
    assert "torchvision" not in "".join(cmds)


def test_ci_runs_the_readme_test_command():
    assert readme_commands()[1] in (REPO / ".ci" / "run").read_text()
