"""Every script in examples/ runs as a subprocess and writes its output under ``--out``.

Convention (documented in each script): ``--out DIR-or-file``.  Here each script gets its own
fresh directory in ``tmp_path`` (given with a trailing "/"), so the test is generic: a new
example is covered as soon as it exists.
"""
from __future__ import annotations

import importlib.util
import os
import subprocess
import sys
from pathlib import Path

import pytest

EXAMPLES = Path(__file__).resolve().parent.parent / "examples"
SCRIPTS = sorted(p for p in EXAMPLES.glob("*.py") if not p.name.startswith("_"))
PNG_MAGIC = b"\x89PNG\r\n\x1a\n"


def _run(script: Path, cwd: Path, *args):
    return subprocess.run([sys.executable, str(script), *args], cwd=cwd, capture_output=True, text=True,
                          timeout=300, env={**os.environ, "MPLBACKEND": "Agg"})


def test_there_are_examples():
    assert SCRIPTS, f"no example scripts in {EXAMPLES}"


@pytest.mark.parametrize("script", SCRIPTS, ids=lambda p: p.name)
def test_example_runs_and_writes_into_out_dir(tmp_path, script):
    out = tmp_path / script.stem
    p = _run(script, tmp_path, "--out", f"{out}/")
    assert p.returncode == 0, p.stderr
    assert "Traceback" not in p.stderr
    written = [f for f in out.rglob("*") if f.is_file()]
    assert written, f"{script.name} wrote nothing into {out}"
    for f in written:
        assert f.stat().st_size > 0
        if f.suffix == ".png":
            assert f.read_bytes()[:8] == PNG_MAGIC


def test_analyse_presets_prints_both_verdicts_and_takes_a_file(tmp_path):
    target = tmp_path / "deep" / "fig.png"
    p = _run(EXAMPLES / "analyse_presets.py", tmp_path, "--out", str(target))
    assert p.returncode == 0, p.stderr
    assert target.read_bytes()[:8] == PNG_MAGIC
    out = p.stdout
    assert "verdict: reference reaches 10 deg on the first swing" in out
    assert "verdict: paper-prototype satisfies eq. 24 (margin 1.090) but cannot stand up" in out
    assert "3.174e+04" in out and "2.911e+04" in out
    assert "rad/s" in out


def test_analyse_presets_out_resolution(tmp_path):
    spec = importlib.util.spec_from_file_location("analyse_presets", EXAMPLES / "analyse_presets.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)                  # no side effects on import: nothing is written
    assert mod.output_path(str(tmp_path)) == tmp_path / "fig15.png"          # existing directory
    assert mod.output_path(f"{tmp_path}/new/") == tmp_path / "new" / "fig15.png"
    assert (tmp_path / "new").is_dir()
    assert mod.output_path(str(tmp_path / "plain")) == tmp_path / "plain" / "fig15.png"   # no suffix: a dir
    assert mod.output_path(str(tmp_path / "a" / "b.png")) == tmp_path / "a" / "b.png"
    assert mod.DEFAULT_OUT == EXAMPLES / "out" / "fig15.png"
