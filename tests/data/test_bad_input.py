"""Every bad input is a one-line TdflowError naming the file, field or value; nothing is skipped."""

from __future__ import annotations

import shutil
from pathlib import Path

import numpy as np
import pytest

from tdflow.cli import main
from tdflow.data import exorl, load

from .helpers import raises


def _rewrite(path: Path, **changes: np.ndarray | None) -> None:
    """Rewrite an episode file with some arrays replaced (None: key dropped)."""
    with np.load(path) as z:
        arrays = {k: z[k] for k in z.files}
    for k, v in changes.items():
        if v is None:
            del arrays[k]
        else:
            arrays[k] = v
    np.savez_compressed(path, **arrays)


def first(folder: Path) -> Path:
    return exorl.list_episodes(folder)[0]


def test_missing_folder(tmp_path: Path) -> None:
    raises(r"nope: dataset folder does not exist", load, tmp_path / "nope")


def test_no_episodes(tmp_path: Path) -> None:
    (tmp_path / "notes.txt").write_text("x")
    raises(r"no ExORL episodes", load, tmp_path)


def test_truncated_npz(maze_copy: Path) -> None:
    f = first(maze_copy)
    data = f.read_bytes()
    f.write_bytes(data[: len(data) // 2])
    raises(rf"{f.name}: truncated or corrupt npz", load, maze_copy)


def test_corrupt_npz(maze_copy: Path) -> None:
    f = exorl.list_episodes(maze_copy)[2]
    f.write_bytes(b"PK\x03\x04" + bytes(range(256)) * 4)
    raises(rf"{f.name}: truncated or corrupt npz", load, maze_copy)


def test_corrupt_member_data(maze_copy: Path) -> None:
    # A valid zip directory but damaged compressed bytes inside: zlib/CRC errors, not a silent skip.
    f = first(maze_copy)
    data = bytearray(f.read_bytes())
    mid = len(data) // 3
    data[mid:mid + 64] = bytes(64)
    f.write_bytes(bytes(data))
    raises(rf"{f.name}: (truncated or corrupt npz|field|missing key)", load, maze_copy)


def test_missing_key(maze_copy: Path) -> None:
    f = first(maze_copy)
    _rewrite(f, physics=None)
    raises(rf"{f.name}: missing key 'physics'", load, maze_copy)


def test_rows_do_not_match_length_in_name(maze_copy: Path) -> None:
    f = first(maze_copy)
    wrong = f.with_name("episode_000000_59.npz")
    f.rename(wrong)
    raises(r"episode_000000_59.npz: field 'observation' has 61 rows, expected LEN\+1 = 60", load, maze_copy)


def test_one_field_with_wrong_rows(maze_copy: Path) -> None:
    f = first(maze_copy)
    with np.load(f) as z:
        action = z["action"][:-1]
    _rewrite(f, action=action)
    raises(rf"{f.name}: field 'action' has 60 rows", load, maze_copy)


def test_reward_shape(maze_copy: Path) -> None:
    f = first(maze_copy)
    _rewrite(f, reward=np.zeros((61, 2), np.float32))
    raises(rf"{f.name}: field 'reward' must have shape \(LEN\+1, 1\)", load, maze_copy)


def test_one_dimensional_field(maze_copy: Path) -> None:
    f = first(maze_copy)
    _rewrite(f, discount=np.ones(61, np.float32))
    raises(rf"{f.name}: field 'discount' must be 2-D", load, maze_copy)


def test_bad_file_name(maze_copy: Path) -> None:
    (maze_copy / "episode_12_5.npz").write_bytes(b"")
    raises(r"episode_12_5.npz: not an ExORL episode name", load, maze_copy)


def test_duplicate_index(maze_copy: Path) -> None:
    shutil.copy(first(maze_copy), maze_copy / "episode_000000_61.npz")
    raises(r"duplicate episode index 000000", load, maze_copy)


def test_wrong_domain(maze_dir: Path) -> None:
    raises(r"dims \(4, 2, 4\) but domain 'cheetah' has \(17, 6, 18\).*another domain", load, maze_dir,
           domain="cheetah")


def test_mixed_domains(maze_copy: Path, cheetah_dir: Path) -> None:
    src = first(cheetah_dir / "buffer")
    shutil.copy(src, maze_copy / "episode_000099_40.npz")
    raises(r"episode_000099_40.npz: field 'observation' has dim 17 but episode_000000_60.npz has 4",
           load, maze_copy)


def test_unknown_task(maze_dir: Path) -> None:
    raises(r"unknown task 'maze-lop'", load, maze_dir, task="maze-lop")


def test_task_of_another_domain(maze_dir: Path) -> None:
    raises(r"task 'walker-run' is not a task of this dataset's domain 'maze'", load, maze_dir, task="walker-run")
    raises(r"task 'walker-run' belongs to domain 'walker', not 'maze'", load, maze_dir, task="walker-run",
           domain="maze")


def test_unknown_domain(maze_dir: Path) -> None:
    raises(r"unknown domain 'hopper'", load, maze_dir, domain="hopper")


def test_cli_reports_one_line(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["coverage", str(tmp_path / "missing")]) == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith("tdflow: error: ") and "missing: dataset folder does not exist" in err
    assert len(err.splitlines()) == 1
