"""The README starts with the two set-up commands and its headline table matches benchmarks/results/."""

import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def test_readme_starts_with_the_two_commands():
    text = (ROOT / "README.md").read_text()
    block = text.split("```bash", 1)[1].split("```", 1)[0].strip().splitlines()
    assert [line.split()[0:2] for line in block] == [["./fleet", "up"], ["./fleet", "test"]]
    assert text.index("```bash") < text.index("##"), "the commands come first"


def test_ci_runs_the_readme_test_command():
    assert "./fleet test" in (ROOT / ".ci" / "run").read_text()


def test_headline_table_is_fresh():
    r = subprocess.run([sys.executable, str(ROOT / "benchmarks" / "headline.py"), "--check"], capture_output=True, text=True)
    assert r.returncode == 0, r.stderr
