"""Policy-conditioned GHMs (paper §5.2): every method trains on ``(s, a, z)`` with ``A' = pi_z(S')``."""

import pytest
import torch

import tdflow
from tdflow.errors import TdflowError
from tdflow.methods import METHODS

Z_DIM = 3


def _data(n=256, ds=2, da=2, seed=0):
    g = torch.Generator().manual_seed(seed)
    s = torch.randn(n, ds, generator=g)
    a = torch.rand(n, da, generator=g) * 2 - 1
    return tdflow.Transitions(obs=s, action=a, next_obs=s + 0.1 * a[:, :ds])


def _family(obs, z):
    # a deterministic policy per z: the action depends on both the state and the embedding
    return torch.tanh(obs[:, :2] * z[:, :1] + z[:, 1:3])


def _z_sampler(n, generator):
    z = torch.randn(n, Z_DIM, generator=generator, device=generator.device)
    return z / z.norm(dim=-1, keepdim=True) * Z_DIM**0.5  # sphere of radius sqrt(d), like FB's prior


@pytest.mark.parametrize("method", sorted(METHODS))
def test_every_method_trains_policy_conditioned(method, tmp_path):
    ghm = tdflow.train(_data(), _family, method=method, gamma=0.9, steps=3, preset="tiny", progress=False,
                       z_sampler=_z_sampler)
    assert ghm.meta["z_dim"] == Z_DIM
    s, a = torch.zeros(4, 2), torch.zeros(4, 2)
    z = _z_sampler(4, torch.Generator().manual_seed(1))
    x = ghm.sample(s, a, 5, z=z, seed=0)
    assert x.shape == (5, 4, 2) and torch.isfinite(x).all()
    with pytest.raises(TdflowError, match="policy-conditioned"):
        ghm.sample(s, a, 5)
    ghm.save(tmp_path / "g.pt")
    again = tdflow.load(tmp_path / "g.pt")
    assert again.meta["z_dim"] == Z_DIM
    assert torch.equal(again.sample(s, a, 5, z=z, seed=0), x)


def test_z_changes_the_prediction():
    ghm = tdflow.train(_data(), _family, method="td2-cfm", gamma=0.9, steps=30, preset="tiny", progress=False,
                       z_sampler=_z_sampler, seed=0)
    s, a = torch.zeros(1, 2), torch.zeros(1, 2)
    z1, z2 = torch.tensor([[1.7, 0.2, 0.1]]), torch.tensor([[-1.7, 0.0, -0.3]])
    assert not torch.allclose(ghm.sample(s, a, 8, z=z1, seed=0), ghm.sample(s, a, 8, z=z2, seed=0))


def test_same_seed_same_conditioned_model():
    kw = dict(method="td2-cfm", gamma=0.9, steps=5, preset="tiny", progress=False, z_sampler=_z_sampler, seed=3)
    a, b = tdflow.train(_data(), _family, **kw), tdflow.train(_data(), _family, **kw)
    for pa, pb in zip(a.nets.parameters(), b.nets.parameters()):
        assert torch.equal(pa, pb)


def test_bad_policy_family_and_sampler():
    with pytest.raises(TdflowError, match="policy\\(obs, z\\)"):
        tdflow.train(_data(), lambda obs: torch.zeros(obs.shape[0], 2), method="td2-cfm", steps=1, preset="tiny",
                     progress=False, z_sampler=_z_sampler)
    with pytest.raises(TdflowError, match="z_sampler"):
        tdflow.train(_data(), _family, method="td2-cfm", steps=1, preset="tiny", progress=False,
                     z_sampler=lambda n, g: torch.zeros(n))
    with pytest.raises(TdflowError, match="shape"):
        tdflow.train(_data(), lambda o, z: torch.zeros(o.shape[0], 5), method="td2-cfm", steps=1, preset="tiny",
                     progress=False, z_sampler=_z_sampler)


def test_unconditioned_ghm_rejects_z():
    ghm = tdflow.train(_data(), lambda o: torch.zeros(o.shape[0], 2), method="td2-cfm", steps=1, preset="tiny",
                       progress=False)
    with pytest.raises(TdflowError, match="not policy-conditioned"):
        ghm.sample(torch.zeros(1, 2), torch.zeros(1, 2), 2, z=torch.zeros(1, 3))
