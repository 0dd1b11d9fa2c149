"""FB training: configs and presets, determinism, target EMA, input checks and B's orthonormality."""

from __future__ import annotations

import pytest
import torch

from tdflow.errors import TdflowError
from tdflow.fb import PRESETS, FBConfig, get_fb_preset, train_fb
from tdflow.fb.train import FBLearner


def test_presets_follow_table_8() -> None:
    p = {d: get_fb_preset(d, "paper") for d in ("walker", "cheetah", "quadruped", "maze")}
    assert [p[d].z_dim for d in p] == [100, 50, 50, 100]
    assert [p[d].batch_size for d in p] == [2048, 1024, 2048, 1024]
    assert [p[d].steps for d in p] == [3_000_000] * 3 + [5_000_000]
    assert [p[d].gamma for d in p] == [0.98, 0.98, 0.98, 0.99]
    assert [p[d].goal_prob for d in p] == [0.0, 0.0, 0.0, 0.5]
    assert (p["maze"].lr_f, p["maze"].lr_b, p["maze"].lr_actor) == (1e-4, 1e-6, 1e-6)
    assert all((c.tau, c.ortho_coef, c.policy_noise, c.noise_clip, c.policy_update_freq, c.reward_samples)
               == (0.01, 1.0, 0.2, 0.3, 1, 250_000) for c in p.values())
    # cpu / tiny keep the algorithm: same d (cpu), gamma, goal prob, noise, EMA and ortho coefficient
    for name in ("cpu", "tiny"):
        for d, c in PRESETS[name].items():
            ref = get_fb_preset(d, "paper")  # every domain's, the OGBench mazes' (not in Table 8) too
            assert (c.gamma, c.goal_prob, c.tau, c.ortho_coef, c.policy_noise, c.noise_clip) == \
                (ref.gamma, ref.goal_prob, ref.tau, ref.ortho_coef, ref.policy_noise, ref.noise_clip)
            assert name != "cpu" or c.z_dim == ref.z_dim
    # the point mazes' cpu preset: the DMC cpu sizes with batch 512, 256 -> 128 wide F and pi, 72k steps, the model
    # an average of the nets from 48k on; no other preset averages
    maze, walker = get_fb_preset("maze", "cpu"), get_fb_preset("walker", "cpu")
    assert (maze.steps, maze.batch_size, maze.forward_hidden, maze.forward_feature, maze.actor_hidden,
            maze.actor_feature, maze.backward_hidden) == (72_000, 512, 256, 128, 256, 128, (256, 256))
    assert (maze.model_ema, maze.model_ema_start) == (2e-4, 48_000)
    assert all(c.model_ema is None for name in PRESETS for d, c in PRESETS[name].items()
               if (name, d) not in {("cpu", "maze"), ("cpu", "ogbench-pointmaze-medium"),
                                    ("cpu", "ogbench-pointmaze-large")})
    assert (walker.steps, walker.batch_size, walker.forward_hidden, walker.actor_hidden) == (24_000, 256, 128, 128)
    assert (maze.lr_f, maze.lr_b, maze.lr_actor) == (walker.lr_f, walker.lr_b, walker.lr_actor) == (1e-3,) * 3


def test_config_errors() -> None:
    with pytest.raises(TdflowError, match="unknown FB preset"):
        get_fb_preset("maze", "huge")
    with pytest.raises(TdflowError, match="unknown domain"):
        get_fb_preset("pendulum", "cpu")
    with pytest.raises(TdflowError, match="unknown field"):
        get_fb_preset("maze", "cpu", zdim=3)
    for bad in (dict(goal_prob=1.5), dict(gamma=1.0), dict(batch_size=1), dict(actor_reduction="max"),
                dict(lr_f=0.0), dict(backward_hidden=())):
        with pytest.raises(TdflowError):
            FBConfig(**bad)
    c = get_fb_preset("maze", "tiny")
    assert FBConfig.from_dict(c.to_dict()) == c


def test_data_checks(maze_data) -> None:
    from tdflow.types import Transitions

    with pytest.raises(TdflowError, match="walker env"):
        train_fb(maze_data, "walker", preset="tiny", steps=1, progress=False)
    with pytest.raises(TdflowError, match="unknown domain"):
        train_fb(maze_data, "mars", preset="tiny", steps=1, progress=False)
    with pytest.raises(TdflowError, match="Transitions"):
        train_fb({"obs": maze_data.obs}, "maze", preset="tiny", steps=1, progress=False)
    big = Transitions(maze_data.obs, maze_data.action * 3.0, maze_data.next_obs)
    with pytest.raises(TdflowError, match=r"\[-1, 1\]"):
        train_fb(big, "maze", preset="tiny", steps=1, progress=False)


def _params(fb) -> list[torch.Tensor]:
    return [p for m in (fb.forward_net, fb.backward_net, fb.actor) for p in m.parameters()]


def test_same_seed_same_parameters(maze_data) -> None:
    a = train_fb(maze_data, "maze", preset="tiny", steps=20, seed=3, progress=False)
    b = train_fb(maze_data, "maze", preset="tiny", steps=20, seed=3, progress=False)
    c = train_fb(maze_data, "maze", preset="tiny", steps=20, seed=4, progress=False)
    assert all(torch.equal(x, y) for x, y in zip(_params(a), _params(b)))
    assert not all(torch.equal(x, y) for x, y in zip(_params(a), _params(c)))
    assert a.meta["train"]["fb_loss"] == b.meta["train"]["fb_loss"]


def test_update_moves_online_and_targets_follow_ema(maze_data) -> None:
    cfg = get_fb_preset("maze", "tiny")
    learner = FBLearner(maze_data, cfg, seed=0)
    before = [p.clone() for p in learner.forward.parameters()]
    actor_before = [p.clone() for p in learner.actor.parameters()]
    m = learner.update()
    assert all(torch.isfinite(v) for v in m.values()) and {"fb_loss", "orth_loss", "q"} <= set(m)
    after = list(learner.forward.parameters())
    assert any(not torch.equal(x, y) for x, y in zip(before, after))
    assert any(not torch.equal(x, y) for x, y in zip(actor_before, learner.actor.parameters()))
    # targets start as copies: after one step, bar = (1 - tau) * theta_0 + tau * theta_1
    for t, b0, b1 in zip(learner.forward_target.parameters(), before, after):
        assert torch.allclose(t, (1 - cfg.tau) * b0 + cfg.tau * b1, atol=1e-7)


# Measured quantity: ||C - I_d||_F / sqrt(d), C = (1/N) sum_n B(s'_n) B(s'_n)^T over the N = 4000 training
# next-states (losses.orthonormality_error; 0 = orthonormal, sqrt(d - 1) = 3.87 = collapsed, sampling
# floor sqrt(d / N) = 0.06). Measured for the tiny preset (d = 16), seeds 0 / 1 / 2: untrained 1.89 / 1.81 /
# 1.81, after 600 steps 0.25 / 0.32 / 0.29. The threshold 0.6 sits 2x above the trained and 3x below the
# untrained values, so the test fails if training does not orthonormalise B or if B starts orthonormal.
ORTHO_THRESHOLD = 0.6


def test_backward_becomes_near_orthonormal(maze_data) -> None:
    cfg = get_fb_preset("maze", "tiny")
    untrained = FBLearner(maze_data, cfg, seed=0).model("maze")
    trained = train_fb(maze_data, "maze", preset="tiny", steps=600, seed=0, progress=False)
    states = maze_data.next_obs
    e0, e1 = untrained.orthonormality_error(states), trained.orthonormality_error(states)
    assert e0 > ORTHO_THRESHOLD, f"untrained B already orthonormal? error {e0:.3f}"
    assert e1 < ORTHO_THRESHOLD, f"B not near-orthonormal after training: error {e1:.3f} (untrained {e0:.3f})"


def test_max_seconds_stops_training_and_says_where(maze_data) -> None:
    """A wall-clock budget ends training early; the model is the one reached and meta says how many steps ran."""
    fb = train_fb(maze_data, "maze", preset="tiny", steps=1_000_000, progress=False, max_seconds=0.5)
    tr = fb.meta["train"]
    assert 0 < tr["steps"] < 1_000_000
    assert tr["train_seconds"] < 30.0
    assert tr["steps_per_second"] == pytest.approx(tr["steps"] / tr["train_seconds"])
    full = train_fb(maze_data, "maze", preset="tiny", steps=7, progress=False, max_seconds=1e6)
    assert full.meta["train"]["steps"] == 7
    with pytest.raises(TdflowError, match="max_seconds must be > 0"):
        train_fb(maze_data, "maze", preset="tiny", steps=7, progress=False, max_seconds=0.0)


def test_resume_continues_bit_for_bit_and_refuses_another_run(maze_data, tmp_path) -> None:
    """30 steps, checkpoint, resume to 60 == 60 steps straight (networks, targets, Adam, RNG restored); the
    checkpoint of another seed or setting is refused in one line naming what differs."""
    straight = train_fb(maze_data, "maze", preset="tiny", steps=60, seed=2, progress=False, log_every=10)
    ckpt = tmp_path / "fb.ckpt"
    first = train_fb(maze_data, "maze", preset="tiny", steps=30, seed=2, progress=False, log_every=10,
                     checkpoint=ckpt, checkpoint_every=10)
    assert ckpt.is_file() and not all(torch.equal(x, y) for x, y in zip(_params(first), _params(straight)))
    resumed = train_fb(maze_data, "maze", preset="tiny", steps=60, seed=2, progress=False, log_every=10,
                       checkpoint=ckpt, resume=True)
    assert resumed.meta["train"]["resumed_from"] == 30 and resumed.meta["train"]["steps"] == 60
    assert all(torch.equal(x, y) for x, y in zip(_params(resumed), _params(straight)))
    assert resumed.meta["train"]["fb_loss"] == straight.meta["train"]["fb_loss"]
    with pytest.raises(TdflowError, match=r"cannot resume .*seed 2 there, 3 here"):
        train_fb(maze_data, "maze", preset="tiny", steps=60, seed=3, progress=False, checkpoint=ckpt, resume=True)
    with pytest.raises(TdflowError, match=r"cannot resume .*lr_f: 0.001 -> 0.0003"):
        train_fb(maze_data, "maze", preset="tiny", steps=60, seed=2, progress=False, checkpoint=ckpt, resume=True,
                 lr_f=3e-4)
    with pytest.raises(TdflowError, match="past the 40 steps"):
        train_fb(maze_data, "maze", preset="tiny", steps=40, seed=2, progress=False, checkpoint=ckpt, resume=True)
    with pytest.raises(TdflowError, match="multiple of log_every"):
        train_fb(maze_data, "maze", preset="tiny", steps=40, progress=False, checkpoint=ckpt, checkpoint_every=15,
                 log_every=10)
    with pytest.raises(TdflowError, match="needs a checkpoint"):
        train_fb(maze_data, "maze", preset="tiny", steps=40, progress=False, resume=True)


def test_max_seconds_leaves_a_checkpoint_to_resume_from(maze_data, tmp_path) -> None:
    """A run stopped by its time budget writes its checkpoint at the step it reached; a resume finishes it."""
    ckpt = tmp_path / "fb.ckpt"
    cut = train_fb(maze_data, "maze", preset="tiny", steps=1_000_000, progress=False, max_seconds=0.3,
                   checkpoint=ckpt, log_every=10)
    reached = cut.meta["train"]["steps"]
    assert 0 < reached < 1_000_000
    done = train_fb(maze_data, "maze", preset="tiny", steps=reached + 10, progress=False, checkpoint=ckpt,
                    resume=True, log_every=10)
    assert done.meta["train"]["resumed_from"] == reached and done.meta["train"]["steps"] == reached + 10


def test_a_checkpoint_that_is_not_fb_training_is_one_line(maze_data, tmp_path) -> None:
    from tdflow.fb.train import fb_checkpoint_step
    from tdflow.training.checkpoint import save_checkpoint

    other = tmp_path / "other.ckpt"
    save_checkpoint(other, {"meta": {"step": 5}})
    assert fb_checkpoint_step(tmp_path / "absent.ckpt") is None
    for call in (lambda: fb_checkpoint_step(other),
                 lambda: train_fb(maze_data, "maze", preset="tiny", steps=10, checkpoint=other, resume=True)):
        with pytest.raises(TdflowError, match="not an FB training checkpoint"):
            call()
    ok = tmp_path / "fb.ckpt"
    train_fb(maze_data, "maze", preset="tiny", steps=100, checkpoint=ok)
    assert fb_checkpoint_step(ok) == 100


def test_model_ema_is_the_polyak_recursion_and_the_model_is_the_average(maze_data) -> None:
    """model_ema = r: after each step, avg <- (1 - r) avg + r theta, from the initial nets; the model is made of
    the averages; off (None) the model is the online nets, and the online nets do not depend on the option."""
    r = 0.25
    plain = FBLearner(maze_data, get_fb_preset("maze", "tiny"), seed=0)
    learner = FBLearner(maze_data, get_fb_preset("maze", "tiny", model_ema=r), seed=0)
    expect = [p.clone() for p in learner.actor.parameters()]
    for _ in range(3):
        plain.update()
        learner.update()
        expect = [(1 - r) * e + r * p for e, p in zip(expect, learner.actor.parameters())]
    assert all(torch.allclose(a, e, atol=1e-6) for a, e in zip(learner.actor_average.parameters(), expect))
    assert all(torch.equal(x, y) for x, y in zip(learner.actor.parameters(), plain.actor.parameters()))
    model = learner.model("maze")
    assert all(torch.equal(x, y) for x, y in zip(model.actor.parameters(), learner.actor_average.parameters()))
    assert all(torch.equal(x, y) for x, y in zip(model.backward_net.parameters(),
                                                 learner.backward_average.parameters()))
    assert not all(torch.equal(x, y) for x, y in zip(model.actor.parameters(), learner.actor.parameters()))
    assert all(torch.equal(x, y) for x, y in zip(plain.model("maze").actor.parameters(), plain.actor.parameters()))


def test_model_ema_resumes_bit_for_bit_and_can_start_on_a_run_saved_without_it(maze_data, tmp_path) -> None:
    """With model_ema, a resume continues the averages bit for bit; a run saved without it may switch it on, and
    its averages start from the checkpoint's nets (meta says at which step); another rate is refused."""
    kw: dict = dict(preset="tiny", seed=1, progress=False, log_every=10)
    straight = train_fb(maze_data, "maze", steps=40, model_ema=0.1, **kw)
    ckpt = tmp_path / "avg.ckpt"
    train_fb(maze_data, "maze", steps=20, model_ema=0.1, checkpoint=ckpt, **kw)
    resumed = train_fb(maze_data, "maze", steps=40, model_ema=0.1, checkpoint=ckpt, resume=True, **kw)
    assert all(torch.equal(x, y) for x, y in zip(_params(resumed), _params(straight)))
    assert resumed.meta["train"]["average_from"] == 0
    with pytest.raises(TdflowError, match=r"cannot resume .*model_ema: 0.1 -> 0.2"):
        train_fb(maze_data, "maze", steps=40, model_ema=0.2, checkpoint=ckpt, resume=True, **kw)
    plain_ckpt = tmp_path / "plain.ckpt"
    train_fb(maze_data, "maze", steps=20, checkpoint=plain_ckpt, **kw)
    late = train_fb(maze_data, "maze", steps=40, model_ema=0.1, checkpoint=plain_ckpt, resume=True, **kw)
    assert late.meta["train"]["average_from"] == 20
    # by hand: the plain run's nets at 20, then the recursion over steps 21..40 of the plain run's online nets
    learner = FBLearner(maze_data, get_fb_preset("maze", "tiny"), seed=1)
    for _ in range(20):
        learner.update()
    expect = [p.clone() for p in learner.actor.parameters()]
    for _ in range(20):
        learner.update()
        expect = [0.9 * e + 0.1 * p for e, p in zip(expect, learner.actor.parameters())]
    assert all(torch.allclose(a, e, atol=1e-6) for a, e in zip(late.actor.parameters(), expect))
    # model_ema_start: one run that starts its averages at step 20 is that two-piece run, bit for bit
    one = train_fb(maze_data, "maze", steps=40, model_ema=0.1, model_ema_start=20, **kw)
    assert one.meta["train"]["average_from"] == 20
    assert all(torch.equal(x, y) for x, y in zip(_params(one), _params(late)))
    cut = tmp_path / "cut.ckpt"  # a checkpoint before the start: the averages still start at 20
    train_fb(maze_data, "maze", steps=10, model_ema=0.1, model_ema_start=20, checkpoint=cut, **kw)
    rest = train_fb(maze_data, "maze", steps=40, model_ema=0.1, model_ema_start=20, checkpoint=cut, resume=True, **kw)
    assert all(torch.equal(x, y) for x, y in zip(_params(rest), _params(one)))
    # a run that ends before the start has no average yet: its model is the online nets it reached
    short = train_fb(maze_data, "maze", steps=10, model_ema=0.1, model_ema_start=20, **kw)
    assert all(torch.equal(x, y) for x, y in zip(_params(short), _params(train_fb(maze_data, "maze", steps=10, **kw))))
    early = tmp_path / "early.ckpt"  # a run saved without averages before the start: they start at 20 too
    train_fb(maze_data, "maze", steps=10, checkpoint=early, **kw)
    rest = train_fb(maze_data, "maze", steps=40, model_ema=0.1, model_ema_start=20, checkpoint=early, resume=True,
                    **kw)
    assert rest.meta["train"]["average_from"] == 20
    assert all(torch.equal(x, y) for x, y in zip(_params(rest), _params(one)))
    with pytest.raises(TdflowError, match="model_ema"):
        get_fb_preset("maze", "tiny", model_ema=0.0)


def test_set_parses_model_ema() -> None:
    from tdflow.fb.config import parse_fb_set

    assert parse_fb_set(["model_ema=2e-4"]) == {"model_ema": 2e-4}
    assert parse_fb_set(["model_ema=None"]) == {"model_ema": None}
    with pytest.raises(TdflowError, match=r"--set 'model_ema=fast': cannot parse"):
        parse_fb_set(["model_ema=fast"])
