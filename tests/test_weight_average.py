"""The planners' weight average (EMA) against its closed form."""

import pytest
import torch
from torch import nn

from lerobot_hdflow.weight_average import WeightAverage, ema_decay


def test_decay_warms_up_then_is_capped():
    assert ema_decay(0, 0.999) == 0.0
    assert ema_decay(10, 0.999) == pytest.approx(0.5)
    assert ema_decay(90, 0.999) == pytest.approx(0.9)
    assert ema_decay(100_000, 0.999) == 0.999


def make_net(seed):
    torch.manual_seed(seed)
    net = nn.BatchNorm1d(3)  # parameters and buffers
    nn.init.normal_(net.weight)
    net.running_mean.normal_()
    return net


def test_updates_follow_the_closed_form_and_copy_buffers():
    live = make_net(0)
    average = WeightAverage({"net": live}, max_decay=0.999)
    assert not average.ready and average.networks({"net": live})["net"] is live
    history = []
    for step in range(3):
        with torch.no_grad():
            live.weight.add_(1.0 + step)
            live.running_mean.mul_(2.0)
        history.append(live.weight.detach().clone())
        average.update({"net": live})
    averaged = average.networks({"net": live})["net"]
    assert averaged is average.averaged["net"] and int(average.num_updates) == 3
    # decays 0 (a copy), 1/11, 2/12
    expected = history[0]
    for step, weights in enumerate(history[1:], start=1):
        d = step / (step + 10)
        expected = d * expected + (1 - d) * weights
    torch.testing.assert_close(averaged.weight, expected)
    assert torch.equal(averaged.running_mean, live.running_mean)
    assert not averaged.weight.requires_grad and live.weight.requires_grad


def test_average_is_saved_with_its_update_count():
    live = make_net(0)
    average = WeightAverage({"net": live}, max_decay=0.9)
    average.update({"net": live})
    restored = WeightAverage({"net": make_net(1)}, max_decay=0.9)
    restored.load_state_dict(average.state_dict())
    assert restored.ready and int(restored.num_updates) == 1
    torch.testing.assert_close(restored.averaged["net"].weight, live.weight)
