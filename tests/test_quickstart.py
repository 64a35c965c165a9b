"""The README's quick start, its own code block run in a small configuration: the smoke-test preset for
``cartpole-exp1``, two rollouts per target, a temporary ``log_dir``. Everything else is the README's text."""

import re
from pathlib import Path

README = Path(__file__).resolve().parents[1] / "README.md"


def quick_start_code() -> str:
    text = README.read_text(encoding="utf-8")
    section = text[text.index("## Quick start"):]
    return re.search(r"```python\n(.*?)```", section, re.S).group(1)


def test_the_readme_quick_start_runs_as_written(tmp_path, capsys):
    code = quick_start_code()
    small = {'PRESETS["cartpole-exp1"]': 'PRESETS["cartpole-tiny"]', "rollouts=100": "rollouts=2",
             '"runs/quickstart': f'"{tmp_path}/quickstart'}
    for old, new in small.items():
        assert code.count(old) >= 1, f"the quick start no longer has {old}: update this test with it"
        code = code.replace(old, new)
    exec(compile(code, "README quick start", "exec"), {})  # noqa: S102 - the repository's own README
    printed = capsys.readouterr().out.strip().splitlines()
    assert len(printed) == 2  # the smoke-test preset's two training targets, one line each
    for line in printed:
        target, cost, success = line.rsplit(" ", 2)
        assert target in ("[-0.5]", "[0.5]") and 0 <= float(cost) <= 1 and 0 <= float(success) <= 1
    assert (tmp_path / "quickstart" / "checkpoint.pt").exists()
