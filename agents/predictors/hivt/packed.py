"""A batch's agents in one axis: only real agents are computed, and only the pairs that exist.

A padded :class:`~.scene.Scene` holds B scenes of N agent rows, most of them padding when
the scenes differ in size (N is the batch's largest). The encoders run on the A real agents
instead (rows observed at least once), and agents interact along the pairs (i, j) of agents
of the same scene (self-pairs included, as the padded form's masks allowed), so the cost of
the agent-agent and global stages follows the sum over scenes of n^2, not B N^2.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch

from .scene import Scene


@dataclass
class PackedAgents:
    scene: torch.Tensor  # (A,) long: the agent's scene in the batch
    row: torch.Tensor  # (A,) long: its row there
    xy: torch.Tensor  # (A, T, 2) ego frame
    valid: torch.Tensor  # (A, T) bool
    heading: torch.Tensor  # (A,) now
    cos: torch.Tensor  # (A,)
    sin: torch.Tensor  # (A,)
    pair_query: torch.Tensor  # (P,) agent i of each pair (the one attending)
    pair_key: torch.Tensor  # (P,) agent j (the one attended to), of the same scene
    shape: tuple[int, int]  # (B, N) of the padded batch

    @property
    def present(self) -> torch.Tensor:
        return self.valid[:, -1]

    def unpack(self, values: torch.Tensor) -> torch.Tensor:
        """(A, ...) per-agent values -> (B, N, ...), zeros on the padding rows."""
        out = values.new_zeros((*self.shape, *values.shape[1:]))
        out[self.scene, self.row] = values
        return out


def pack(scene: Scene) -> PackedAgents:
    b, n = scene.heading.shape
    which, row = scene.valid.any(-1).nonzero(as_tuple=True)
    pair_query, pair_key = (which[:, None] == which[None, :]).nonzero(as_tuple=True)
    heading = scene.heading[which, row]
    return PackedAgents(scene=which, row=row, xy=scene.xy[which, row], valid=scene.valid[which, row], heading=heading,
                        cos=heading.cos(), sin=heading.sin(), pair_query=pair_query, pair_key=pair_key, shape=(b, n))
