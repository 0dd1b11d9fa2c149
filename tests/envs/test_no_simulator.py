"""Without MuJoCo and dm_control: tdflow imports, reads specs and rewards, and trains FB and GHMs on data.

A fresh interpreter whose import system refuses ``mujoco`` and ``dm_control`` (as on a machine where they are
not installed) runs the script below; building a simulator then fails with a one-line ``TdflowError``.
"""

from __future__ import annotations

import subprocess
import sys
import textwrap

SCRIPT = textwrap.dedent('''
    import importlib.abc, sys

    class Refuse(importlib.abc.MetaPathFinder):
        def find_spec(self, name, path, target=None):
            if name.split(".")[0] in ("mujoco", "dm_control"):
                raise ImportError(f"No module named {name!r}")
            return None

    sys.meta_path.insert(0, Refuse())
    import numpy as np, torch
    import tdflow, tdflow.api, tdflow.cli, tdflow.fb, tdflow.bench.exact, tdflow.experiments, tdflow.planning
    from tdflow.envs import ghm_state, make, reward_fn, task_spec
    from tdflow.errors import TdflowError
    from tdflow.fb import train_fb
    from tdflow.types import Transitions

    assert task_spec("quadruped-walk").obs_dim == 78 and task_spec("maze-loop").action_dim == 2
    r = reward_fn("maze-reach_top_left")(np.array([[-0.15, 0.15, 0.0, 0.0], [0.2, -0.2, 0.0, 0.0]]))
    assert r[0] > 0.99 and r[1] < 0.01, r
    assert ghm_state("maze", np.zeros((3, 4))).shape == (3, 4)
    for name in ("maze-loop", "walker-run"):
        try:
            make(name)
        except TdflowError as e:
            msg = str(e)
            assert "\\n" not in msg and "MuJoCo and dm_control" in msg and "dm-control==" in msg, msg
        else:
            raise AssertionError(f"make({name!r}) built a simulator")
    g = torch.Generator().manual_seed(0)
    obs = torch.rand(256, 4, generator=g) * 0.58 - 0.29
    act = torch.rand(256, 2, generator=g) * 2 - 1
    fb = train_fb(Transitions(obs, act, obs + 0.01 * act.repeat(1, 2)), "maze", preset="tiny", steps=3,
                  progress=False)
    assert fb.domain == "maze"
    from tdflow.envs.toy import make_world
    world = make_world("linear-gaussian")
    ghm = tdflow.train(world.dataset(512, seed=0), world.policy, method="td2-cfm", gamma=0.9, steps=3,
                       preset="tiny", progress=False)
    assert ghm.sample(world.dataset(4, seed=1).obs, world.dataset(4, seed=1).action, 2).shape[:2] == (2, 4)
    left = sorted(m for m in sys.modules if m.split(".")[0] in ("mujoco", "dm_control"))
    assert not left, left
    print("no-simulator OK")
''')


def test_tdflow_imports_and_trains_fb_without_mujoco_or_dm_control():
    out = subprocess.run([sys.executable, "-c", SCRIPT], capture_output=True, text=True, timeout=300)
    assert out.returncode == 0, out.stderr[-3000:]
    assert "no-simulator OK" in out.stdout
