"""The graph that is exported: two image inputs (goal lane first) and the logits."""

from __future__ import annotations

import torch
from torch import nn

from rtd_edge.network import RTDNet


class PairGraph(nn.Module):
    """goal [1, 3, H, W], current [1, 3, H, W] (normalized) -> logits [1, 2, H, W].

    Two inputs instead of one 6-channel tensor, so the goal lane can be run on its own later.
    """

    def __init__(self, model: RTDNet):
        super().__init__()
        self.model = model

    def forward(self, goal: torch.Tensor, current: torch.Tensor) -> torch.Tensor:
        return self.model.detect(self.model.encode_goal(goal), current)


class GoalLaneGraph(nn.Module):
    """goal [1, 3, H, W] -> the goal lane's maps: what a robot can compute once per viewpoint."""

    def __init__(self, model: RTDNet):
        super().__init__()
        self.model = model

    def forward(self, goal: torch.Tensor) -> tuple[torch.Tensor, ...]:
        return tuple(self.model.encode_goal(goal))


class DetectFromGoalGraph(nn.Module):
    """(the goal lane's maps, current [1, 3, H, W]) -> logits: the current lane and the fusion only."""

    def __init__(self, model: RTDNet):
        super().__init__()
        self.model = model

    def forward(self, *maps_then_current: torch.Tensor) -> torch.Tensor:
        *goal_maps, current = maps_then_current
        return self.model.detect(goal_maps, current)
