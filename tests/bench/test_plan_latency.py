"""`tdflow bench plan-latency`: the planning-step timer without the simulator."""

import json

import pytest
import torch

from tdflow import envs
from tdflow.bench.plan_latency import DOMAIN_DIMS, PlanLatencyConfig, build_untrained, run_plan_latency
from tdflow.cli import main
from tdflow.errors import TdflowError
from tdflow.planning.gpi import ghm_values


@pytest.mark.parametrize("task", ["maze-loop", "walker-walk", "cheetah-run"])
def test_domain_dims_are_the_simulators(task):
    spec = envs.make(task).spec
    assert DOMAIN_DIMS[spec.domain] == (spec.obs_dim, spec.action_dim) and spec.state_dim == spec.obs_dim


def test_paper_study_sizes():
    ghm, fb, gp = build_untrained(PlanLatencyConfig(domain="walker", study="paper"), torch.device("cpu"))
    assert (gp.num_candidates, gp.num_samples) == (256, 128)  # eq. 15 at the paper's settings
    assert fb.z_dim == 100 and ghm.meta["z_dim"] == 100 and ghm.state_dim == 24
    widths = {d for v in ghm.nets.state_dict().values() if v.ndim == 2 for d in v.shape}
    assert 1024 in widths and 128 not in widths  # the paper-multi GHM is 1,024 wide, not the cpu preset's 128


def test_run_times_the_real_gpi_step(tmp_path, capsys):
    cfg = PlanLatencyConfig(domain="maze", study="tiny", episodes=2, repeats=2, warmup=0)
    r = run_plan_latency(cfg)
    assert r["ghm_samples_per_step"] == 2 * r["num_candidates"] * r["num_samples"]
    for k in ("ghm_gpi", "fb_gpi"):
        assert 0 < r[k]["min_s"] <= r[k]["median_s"] <= r[k]["max_s"] and r[k]["cpu_median_s"] >= 0
    # the timed call is ghm_values itself: same networks, same inputs -> finite (E, K) values
    ghm, fb, gp = build_untrained(cfg, torch.device("cpu"))
    z = fb.sample_z_uniform(2 * gp.num_candidates, torch.Generator().manual_seed(0)).reshape(2, -1, fb.z_dim)
    v = ghm_values(ghm, fb.act, lambda x: -(x**2).sum(-1), torch.zeros(2, 4), z, gp.num_samples)
    assert v.shape == (2, gp.num_candidates) and torch.isfinite(v).all()
    out = tmp_path / "lat.json"
    assert main(["bench", "plan-latency", "--study", "tiny", "--repeats", "1", "--warmup", "0",
                 "--json", str(out)]) == 0
    assert "GHM-GPI planning step" in capsys.readouterr().out and json.loads(out.read_text())["ghm_gpi"]


def test_bad_input_is_one_line():
    with pytest.raises(TdflowError, match="unknown planning domain 'quadruped'"):
        run_plan_latency(PlanLatencyConfig(domain="quadruped", study="tiny"))
    with pytest.raises(TdflowError, match="precision"):
        run_plan_latency(PlanLatencyConfig(study="tiny", precision="fp8"))
    with pytest.raises(TdflowError, match="no planning-study preset"):
        run_plan_latency(PlanLatencyConfig(study="huge"))
