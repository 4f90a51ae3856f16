"""The graph that is traced: two image inputs (goal lane first), the logits and the goal lane's maps."""

from __future__ import annotations

import torch
from torch import nn

from rtd_edge.network import RTDNet


class PairAndGoalMapsGraph(nn.Module):
    """goal [1, 3, H, W], current [1, 3, H, W] (normalized) -> (logits [1, 2, H, W], *the goal lane's maps).

    Two inputs instead of one 6-channel tensor, and the goal lane's maps as outputs, so that one trace
    holds all three exported graphs: the pair graph (inputs -> logits), the goal lane (goal -> maps,
    what a robot computes once per viewpoint) and detect-from-goal (maps, current -> logits) are cut
    from it (onnx_export.TracedGraphs): the same nodes as tracing each on its own, in one trace instead of three.
    """

    def __init__(self, model: RTDNet):
        super().__init__()
        self.model = model   # initializers are named model.*, whichever graph is cut

    def forward(self, goal: torch.Tensor, current: torch.Tensor) -> tuple[torch.Tensor, ...]:
        goal_maps = self.model.encode_goal(goal)
        return (self.model.from_goal_maps(goal_maps, current), *goal_maps)
