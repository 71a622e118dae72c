"""``iim_gcn``: the task progress module G (paper, section 3.3) as a plain graph convolutional network.

From data to loss, in the order ``forward`` runs it:

1. ``observation.keypoints`` (B, h, 19, 3): per side view the 19 detected keypoints, pixel x, y and
   confidence (f's output on each of the h = 15 views).
2. Node features o_i = <x_i, c_i>: the pixel position normalised by the view size (x / W - 0.5,
   y / H - 0.5, so a node of the image centre is 0) and the confidence.
3. The mean state S̄ over the h views (the paper averages the h graphs): (B, 19, 3).
4. ``num_layers`` GCN layers (Kipf & Welling), H <- ReLU(Â H W) with the fixed skeleton graph
   (``skeleton.EDGES``) and Â = D^-1/2 (A + I) D^-1/2 (:func:`normalized_adjacency`).
5. Readout: the 19 node embeddings are concatenated, not pooled, because the nodes have fixed identities
   (a raised handle and a raised bottom are different states; mean pooling would confuse them), then a
   linear layer gives 3 logits: ordinary pick (p1), final pick (p2), end.
6. Loss: cross entropy against the demonstrated category ``action[0]`` (0 p1, 1 p2, 2 end), the paper's
   "standard cross entropy loss"; knot frames (3, 4) are masked out.
"""

from __future__ import annotations

from typing import Any

import numpy as np
import torch
import torch.nn.functional as F
from iim_lerobot.task.actions import KIND
from iim_lerobot.task.skeleton import NUM_KEYPOINTS, adjacency
from lerobot.policies.pretrained import PreTrainedPolicy
from lerobot.utils.constants import ACTION
from torch import Tensor, nn

from lerobot_policy_iim.gcn.configuration_iim_gcn import CATEGORY_NAMES, KEYPOINTS_KEY, IIMGcnConfig
from lerobot_policy_iim.hub import IIMCardMixin

NUM_CLASSES = len(CATEGORY_NAMES)


def normalized_adjacency(a: Any) -> Tensor:
    """Â = D^-1/2 (A + I) D^-1/2 of a symmetric 0/1 adjacency (N, N) without self loops; D is the degree
    matrix of A + I (every degree >= 1, so the inverse square root exists)."""
    a = torch.as_tensor(np.asarray(a), dtype=torch.float32)
    if a.ndim != 2 or a.shape[0] != a.shape[1]:
        raise ValueError(f"normalized_adjacency: need a square matrix, got shape {tuple(a.shape)}")
    if not torch.equal(a, a.T):
        raise ValueError("normalized_adjacency: the adjacency must be symmetric (an undirected skeleton)")
    a_hat = a + torch.eye(a.shape[0])
    d = a_hat.sum(dim=1).rsqrt()
    return d[:, None] * a_hat * d[None, :]


class GCNLayer(nn.Module):
    """H' = Â H W + b for node features H (B, N, in) and a fixed Â (N, N)."""

    def __init__(self, in_dim: int, out_dim: int):
        super().__init__()
        self.linear = nn.Linear(in_dim, out_dim)

    def forward(self, h: Tensor, a_norm: Tensor) -> Tensor:
        return torch.einsum("ij,bjf->bif", a_norm, self.linear(h))


class SkeletonGCN(nn.Module):
    """Mean skeleton state (B, 19, 3) -> category logits (B, 3)."""

    def __init__(self, hidden_dim: int = 64, num_layers: int = 3, dropout: float = 0.1):
        super().__init__()
        self.register_buffer("a_norm", normalized_adjacency(adjacency()))
        dims = [3] + [hidden_dim] * num_layers
        self.layers = nn.ModuleList(GCNLayer(i, o) for i, o in zip(dims[:-1], dims[1:], strict=True))
        self.dropout = nn.Dropout(dropout)
        self.classifier = nn.Linear(NUM_KEYPOINTS * hidden_dim, NUM_CLASSES)

    def forward(self, nodes: Tensor) -> Tensor:
        h = nodes
        for layer in self.layers:
            h = self.dropout(F.relu(layer(h, self.a_norm)))
        return self.classifier(h.flatten(1))


def check_keypoints(kp: Any, num_views: int) -> Tensor:
    """(B, h, 19, 3) or (h, 19, 3) finite float keypoints -> float (B, h, 19, 3); errors name the feature."""
    if not isinstance(kp, Tensor):
        raise TypeError(f"iim_gcn: '{KEYPOINTS_KEY}' must be a torch.Tensor, got {type(kp).__name__}")
    if kp.ndim == 3:
        kp = kp.unsqueeze(0)
    if kp.ndim != 4 or tuple(kp.shape[1:]) != (num_views, NUM_KEYPOINTS, 3):
        raise ValueError(
            f"iim_gcn: '{KEYPOINTS_KEY}' must have shape (B, {num_views}, {NUM_KEYPOINTS}, 3) "
            f"(views, keypoints, x/y/confidence), got {tuple(kp.shape)}"
        )
    if not torch.isfinite(kp).all():
        rows = sorted({int(i) for i in (~torch.isfinite(kp)).flatten(1).any(dim=1).nonzero().flatten()})[:5]
        raise ValueError(f"iim_gcn: '{KEYPOINTS_KEY}' contains NaN or infinite values (batch rows {rows})")
    return kp.float()


def category_loss(logits: Tensor, action: Tensor, reduction: str = "mean") -> tuple[Tensor, dict]:
    """Cross entropy of (B, 3) category logits against the demonstrated category ``action[:, 0]`` (0 p1,
    1 p2, 2 end); knot frames (kinds 3, 4) are not adjusting steps and count for nothing. Shared by G and
    the VBE classifiers, which differ only in what they read."""
    label = torch.round(action[:, KIND].float()).long().to(logits.device)
    keep = (label >= 0) & (label < NUM_CLASSES)
    per_frame = F.cross_entropy(logits, label.clamp(0, NUM_CLASSES - 1), reduction="none") * keep
    if reduction == "none":
        return per_frame, {}
    n = int(keep.sum())
    loss = per_frame.sum() / max(n, 1) if n else logits.sum() * 0.0
    acc = float((logits.argmax(dim=1) == label)[keep].float().mean()) if n else float("nan")
    return loss, {"accuracy": acc, "frames": float(n)}


class IIMGcnPolicy(IIMCardMixin, PreTrainedPolicy):
    """G as a LeRobot policy: ``forward`` is the training loss; ``predict_proba`` and ``select_action``
    classify."""

    config_class = IIMGcnConfig
    name = "iim_gcn"

    def __init__(self, config: IIMGcnConfig, **kwargs: Any) -> None:
        # make_policy passes dataset_stats / dataset_meta: node features are normalised by the view size.
        super().__init__(config)
        config.validate_features()
        self.config = config
        self.model = SkeletonGCN(config.hidden_dim, config.num_layers, config.dropout)
        h, w = config.resolved_view_size
        self.register_buffer("scale", torch.tensor([1.0 / w, 1.0 / h, 1.0]), persistent=False)
        self.register_buffer("shift", torch.tensor([0.5, 0.5, 0.0]), persistent=False)

    def get_optim_params(self) -> Any:
        return self.parameters()

    def reset(self) -> None:
        """G classifies each step on its own."""

    def mean_state(self, keypoints: Tensor) -> Tensor:
        """Steps 2-3: (B, h, 19, 3) pixels + confidence -> (B, 19, 3) mean normalised node features."""
        return (keypoints * self.scale - self.shift).mean(dim=1)

    def _keypoints(self, batch: dict[str, Tensor]) -> Tensor:
        if KEYPOINTS_KEY not in batch:
            raise KeyError(
                f"iim_gcn reads '{KEYPOINTS_KEY}' (keypoints of the {self.config.num_views} side views, "
                f"from f / iim-annotate-keypoints); the batch has keys {sorted(batch)}"
            )
        return check_keypoints(batch[KEYPOINTS_KEY], self.config.num_views).to(self.scale.device)

    def forward(self, batch: dict[str, Tensor], reduction: str = "mean") -> tuple[Tensor, dict]:
        kp = self._keypoints(batch)
        if ACTION not in batch:
            raise KeyError(
                f"iim_gcn trains on '{ACTION}' (its [0] is the category); batch has {sorted(batch)}"
            )
        logits = self.model(self.mean_state(kp))
        return category_loss(logits, batch[ACTION], reduction)

    @torch.no_grad()
    def predict_proba(self, keypoints: Tensor) -> Tensor:
        """(B, h, 19, 3) or (h, 19, 3) keypoints -> (B, 3) probabilities of p1, p2, end (eval mode)."""
        kp = check_keypoints(keypoints, self.config.num_views).to(self.scale.device)
        was = self.training
        self.eval()
        try:
            return F.softmax(self.model(self.mean_state(kp)), dim=1)
        finally:
            self.train(was)

    @torch.no_grad()
    def select_action(self, batch: dict[str, Tensor], **kwargs: Any) -> Tensor:
        """The category as G's "action": (B, 1) float, 0 p1, 1 p2, 2 end (the value of ``action[0]``).
        G alone moves nothing; the IIM loop turns it into a primitive with φ."""
        return self.predict_proba(self._keypoints(batch)).argmax(dim=1, keepdim=True).float()

    @torch.no_grad()
    def predict_action_chunk(self, batch: dict[str, Tensor], **kwargs: Any) -> Tensor:
        return self.select_action(batch).unsqueeze(1)
