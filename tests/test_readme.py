"""The README's usage examples run as written (at a tiny size): its ``wbp synth`` line makes the scene folder
that its Python example then localises."""

import re
import shlex
from pathlib import Path

import numpy as np

from wbp.apps.cli import main

README = Path(__file__).resolve().parents[1] / "README.md"


def _block(text: str, after: str, lang: str) -> str:
    """The first fenced ``lang`` block after the line ``after``."""
    start = text.index(after)
    m = re.compile(rf"^```{lang}\n(.*?)^```", re.S | re.M).search(text, start)
    assert m, f"no {lang} block after {after!r} in README.md"
    return m.group(1)


def _swap(code: str, old: str, new: str) -> str:
    assert code.count(old) == 1, f"README's Python example no longer holds {old!r}: update this test"
    return code.replace(old, new)


def test_readme_python_example_runs_on_its_synth_scene(tmp_path, monkeypatch):
    text = README.read_text()
    synth = next(
        line.split("#")[0]
        for line in _block(text, "## Using it", "bash").splitlines()
        if line.startswith("wbp synth ")
    )
    argv = shlex.split(synth)[1:]
    argv[argv.index("--scenes") + 1] = "1"
    monkeypatch.chdir(tmp_path)
    assert main([*argv, "--width", "96", "--height", "72", "--device", "cpu"]) == 0

    code = _block(text, "From Python:", "python")
    code = _swap(code, "Config()", "Config(n_particles=8, n_iterations=1, max_rays=4)")
    code = _swap(code, 'device="cuda:0"', 'device="cpu"')
    namespace: dict = {}
    exec(compile(code, "README.md", "exec"), namespace)
    est = namespace["result"].estimates
    assert set(est) == {o.name for o in namespace["scene"].objects}
    for e in est.values():
        for T in e.parts.values():
            assert T.shape == (4, 4) and np.all(np.isfinite(T))
