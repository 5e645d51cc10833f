"""The README's "Use it from Python" example runs as written."""

import re
import runpy
from pathlib import Path

README = Path(__file__).resolve().parents[1] / "README.md"


def test_readme_python_example_runs(tmp_path, capsys):
    text = README.read_text()
    section = text.split("## Use it from Python", 1)[1].split("\n## ", 1)[0]
    blocks = re.findall(r"```python\n(.*?)```", section, re.S)
    assert len(blocks) == 1
    script = tmp_path / "example.py"
    script.write_text(blocks[0])
    runpy.run_path(str(script), run_name="__main__")
    out = capsys.readouterr().out.splitlines()
    assert out[0].startswith("UR10 at 1.6 m")
    rates = [float(re.search(r"success ([0-9.]+) over 22 rollouts", line).group(1)) for line in out[1:]]
    assert len(rates) == 2 and all(0.0 <= r <= 1.0 for r in rates)
