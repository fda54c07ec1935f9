"""The "explore" prefill policy's bursts (core/agent.py)."""

import torch

from wmrmoe_ray.core.agent import Agent
from wmrmoe_ray.core.config import MethodConfig, build_parts
from wmrmoe_ray.core.layout import DEFAULT_LAYOUT


def drive(random_bursts, steps=30, batch=6):
    torch.manual_seed(0)
    cfg = MethodConfig.from_preset(
        "debug",
        {
            "training": {
                "prefill_burst_prob": 1.0,  # a burst starts as soon as the last one ends
                "prefill_burst_len": [10, 10],
                "prefill_noise": 0.0,
                "prefill_random_bursts": random_bursts,
            }
        },
    )
    agent = Agent(build_parts(cfg), cfg)
    gen = torch.Generator().manual_seed(1)
    state = agent.initial_state(batch)
    obs = torch.zeros(batch, DEFAULT_LAYOUT.obs_dim)
    actions = []
    for t in range(steps):
        a, state, _ = agent.step(
            state,
            obs,
            torch.full((batch,), float(t == 0)),
            lagrange_lambda=0.0,
            generator=gen,
            mode="explore",
        )
        actions.append(a)
    return torch.stack(actions, 1)  # (B, T, A)


def test_random_bursts_draw_a_fresh_action_over_the_whole_box_every_step():
    held = drive(0.0)  # bursts of 10 steps back to back from the first step: one action held per burst
    assert (held[:, 1:10] - held[:, :9]).abs().max() < 1e-6
    assert (held[:, 10] - held[:, 9]).abs().max() > 0.0
    assert held[..., 1].abs().max() <= 0.4 + 1e-6  # prefill_burst_steer bounds a swerve
    fresh = drive(1.0)
    assert (fresh[:, 1:] - fresh[:, :-1]).abs().min() > 0.0  # a new action every step
    assert fresh[..., 1].abs().max() > 0.9 and fresh[..., 0].min() < -0.9  # the whole action box


def test_random_bursts_off_leave_the_explore_stream_as_it_was():
    """With the share at 0 no extra random numbers are drawn: prefills of earlier runs replay."""
    assert torch.equal(drive(0.0, steps=12), drive(0.0, steps=12))
    assert not torch.equal(drive(0.0, steps=12), drive(0.5, steps=12))
