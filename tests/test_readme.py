"""The README's Python example runs as written (only its sizes are cut: fewer steps, less data, tiny networks)."""

from __future__ import annotations

import os
import re
from pathlib import Path

import pytest
import torch

README = Path(__file__).resolve().parent.parent / "README.md"
# what the test shrinks, as (text in the README, what runs instead); each must be in the block
SHRINK = [
    ("world.dataset(100_000, seed=0)", "world.dataset(2_000, seed=0)"),
    ("steps=5_000, seed=0)", 'steps=20, seed=0, preset="tiny")'),
]


def python_blocks(text: str) -> list[str]:
    return re.findall(r"^```python\n(.*?)^```", text, flags=re.S | re.M)


def test_the_python_example_runs(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    blocks = python_blocks(README.read_text())
    assert len(blocks) == 1, "one Python example in the README"
    code = blocks[0]
    for old, new in SHRINK:
        assert old in code, f"the README example no longer contains {old!r}; update SHRINK"
        code = code.replace(old, new)
    monkeypatch.chdir(tmp_path)  # it saves ghm.safetensors in the working folder
    monkeypatch.setenv("MUJOCO_GL", os.environ.get("MUJOCO_GL", "disable"))
    scope: dict[str, object] = {}
    exec(compile(code, str(README), "exec"), scope)  # noqa: S102 - the project's own README
    x, lp, q, ghm = scope["x"], scope["lp"], scope["q"], scope["ghm"]
    assert isinstance(x, torch.Tensor) and x.shape == (256, 8, 2)
    assert isinstance(lp, torch.Tensor) and lp.shape == (256, 8) and torch.isfinite(lp).all()
    assert isinstance(q, torch.Tensor) and q.shape == (8,) and torch.isfinite(q).all()
    assert (tmp_path / "ghm.safetensors").is_file() and ghm.gamma == 0.95
