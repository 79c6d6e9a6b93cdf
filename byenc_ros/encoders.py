"""Point cloud encoder backbones of the paper (Fig. 3) and the SimCLR projection head.

Both backbones take (B, N, 6) XYZ+RGB batches and return the (B, 128) representation used for the
memory bank; the projection head (128 -> 256 -> 32) is used only by the contrastive loss. Point-wise
layers run channels-last as Linear on (B * N, C), which measured ~20 % faster on CPU than Conv1d(k=1).
"""

from __future__ import annotations

import copy
from collections.abc import Sequence

import torch
from torch import nn


class PointwiseMLP(nn.Module):
    """Shared per-point Linear + BatchNorm + ReLU layers on (B, N, C) tensors.

    last_relu=False leaves the final ReLU to the caller: ReLU commutes with max-pooling, so applying it
    after the pool gives the same result on a tensor N times smaller.
    """

    def __init__(self, in_dim: int, widths: Sequence[int], last_relu: bool = True) -> None:
        super().__init__()
        layers: list[nn.Module] = []
        for width in widths:
            layers += [nn.Linear(in_dim, width, bias=False), nn.BatchNorm1d(width), nn.ReLU(inplace=True)]
            in_dim = width
        self.layers = nn.Sequential(*(layers if last_relu else layers[:-1]))
        self.out_dim = in_dim

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        batch, count, channels = x.shape
        return self.layers(x.reshape(batch * count, channels)).reshape(batch, count, self.out_dim)


class PointNet(nn.Module):
    """PointNet: shared MLP 64, 64, 128, 1024 -> max-pool -> MLP with BatchNorm 512, 256 -> Linear 128."""

    def __init__(
        self,
        in_dim: int = 6,
        point_widths: Sequence[int] = (64, 64, 128, 1024),
        global_widths: Sequence[int] = (512, 256),
        embed_dim: int = 128,
    ) -> None:
        super().__init__()
        self.point_mlp = PointwiseMLP(in_dim, point_widths, last_relu=False)
        layers: list[nn.Module] = []
        width = self.point_mlp.out_dim
        for out in global_widths:
            layers += [nn.Linear(width, out, bias=False), nn.BatchNorm1d(out), nn.ReLU(inplace=True)]
            width = out
        layers.append(nn.Linear(width, embed_dim))
        self.global_mlp = nn.Sequential(*layers)
        self.embed_dim = embed_dim

    def forward(self, points: torch.Tensor) -> torch.Tensor:
        return self.global_mlp(torch.relu(self.point_mlp(points).max(dim=1).values))


def knn_indices(features: torch.Tensor, k: int) -> torch.Tensor:
    """(B, N, C) -> (B, N, k) indices of each point's k nearest points in feature space (itself included).

    Ranks |x_j|^2 - 2 x_i.x_j (the squared distance less the |x_i|^2 that is constant per row); no
    gradient flows through the neighbour choice.
    """
    with torch.no_grad():
        squared = (features * features).sum(dim=-1)
        scores = squared.unsqueeze(1) - 2.0 * features @ features.transpose(1, 2)
        return scores.topk(k, dim=-1, largest=False).indices


class EdgeConv(nn.Module):
    """Dynamic EdgeConv: max over the k feature-space neighbours j of ReLU(BN(Θ (x_j - x_i) + Φ x_i)).

    The edge linear map is split as (Φ - Θ) x_i + Θ x_j, so it runs per point and only the sum is
    formed per edge; the ReLU is applied after the max over neighbours (they commute).
    """

    def __init__(self, in_dim: int, out_dim: int, k: int = 10) -> None:
        super().__init__()
        self.k = k
        self.center = nn.Linear(in_dim, out_dim, bias=False)
        self.neighbor = nn.Linear(in_dim, out_dim, bias=False)
        self.norm = nn.BatchNorm1d(out_dim)
        self.out_dim = out_dim

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        batch, count, _ = x.shape
        k = min(self.k, count)
        idx = knn_indices(x, k) + torch.arange(batch, device=x.device).view(batch, 1, 1) * count
        # embedding() is a row gather whose backward measured 2-3x faster than advanced indexing's
        table = self.neighbor(x).reshape(batch * count, self.out_dim)
        neighbors = nn.functional.embedding(idx.reshape(-1), table)
        edges = neighbors.view(batch, count, k, self.out_dim) + self.center(x).unsqueeze(2)
        edges = self.norm(edges.reshape(-1, self.out_dim)).view(batch, count, k, self.out_dim)
        return torch.relu(edges.max(dim=2).values)


class DGCNN(nn.Module):
    """DGCNN: MLP 64, 64 -> EdgeConv -> MLP 64 -> EdgeConv -> concat of both -> Linear 128 -> max-pool."""

    def __init__(self, in_dim: int = 6, width: int = 64, k: int = 10, embed_dim: int = 128) -> None:
        super().__init__()
        self.input_mlp = PointwiseMLP(in_dim, (width, width))
        self.edge1 = EdgeConv(width, width, k)
        self.middle_mlp = PointwiseMLP(width, (width,))
        self.edge2 = EdgeConv(width, width, k)
        self.out = nn.Linear(2 * width, embed_dim)
        self.embed_dim = embed_dim

    def forward(self, points: torch.Tensor) -> torch.Tensor:
        first = self.edge1(self.input_mlp(points))
        second = self.edge2(self.middle_mlp(first))
        return self.out(torch.cat([first, second], dim=-1)).max(dim=1).values


class ProjectionHead(nn.Module):
    """SimCLR projection MLP 256, 32 (no normalisation layers); used only for the contrastive loss."""

    def __init__(self, in_dim: int = 128, hidden_dim: int = 256, out_dim: int = 32) -> None:
        super().__init__()
        self.layers = nn.Sequential(
            nn.Linear(in_dim, hidden_dim), nn.ReLU(inplace=True), nn.Linear(hidden_dim, out_dim)
        )

    def forward(self, embeddings: torch.Tensor) -> torch.Tensor:
        return self.layers(embeddings)


ARCHITECTURES: dict[str, type[nn.Module]] = {"pointnet": PointNet, "dgcnn": DGCNN}


def _folded_linear(linear: nn.Linear, norm: nn.BatchNorm1d, shift: bool = True) -> nn.Linear:
    """One Linear computing norm(linear(x)) with the norm's running statistics (eval mode); shift=False: only its
    scale (for the second of two summed maps, the first taking the shift)."""
    scale = norm.weight / torch.sqrt(norm.running_var + norm.eps)
    folded = nn.Linear(linear.in_features, linear.out_features, bias=shift or linear.bias is not None,
                       device=linear.weight.device, dtype=linear.weight.dtype)
    folded.weight.copy_(linear.weight * scale[:, None])
    if shift:
        bias = linear.bias if linear.bias is not None else torch.zeros_like(norm.running_mean)
        folded.bias.copy_((bias - norm.running_mean) * scale + norm.bias)
    elif linear.bias is not None:
        folded.bias.copy_(linear.bias * scale)
    return folded


def _foldable(norm: nn.Module) -> bool:
    return isinstance(norm, nn.BatchNorm1d) and norm.affine and norm.running_mean is not None


def fold_batchnorm(module: nn.Module) -> nn.Module:
    """An eval-mode copy in which each Linear followed by a BatchNorm1d (in any nn.Sequential) is one Linear,
    and each EdgeConv's BatchNorm is folded into its two Linears (the norm of a sum of two linear maps): the same
    function up to float rounding, without the normalisation passes over every point's (and edge's) features."""
    folded = copy.deepcopy(module).eval()
    with torch.no_grad():
        for edge in [m for m in folded.modules() if isinstance(m, EdgeConv) and _foldable(m.norm)]:
            edge.center = _folded_linear(edge.center, edge.norm)
            edge.neighbor = _folded_linear(edge.neighbor, edge.norm, shift=False)
            edge.norm = nn.Identity()
        for sequential in [m for m in folded.modules() if isinstance(m, nn.Sequential)]:
            layers, kept = list(sequential), []
            while layers:
                layer = layers.pop(0)
                if isinstance(layer, nn.Linear) and layers and _foldable(layers[0]):
                    layer = _folded_linear(layer, layers.pop(0))
                kept.append(layer)
            for index in range(len(sequential) - 1, -1, -1):
                del sequential[index]
            for layer in kept:
                sequential.append(layer)
    return folded


def build_encoder(arch: str, **kwargs: object) -> nn.Module:
    """Encoder by name ('pointnet' or 'dgcnn'); kwargs override the paper's layer sizes."""
    if arch not in ARCHITECTURES:
        raise ValueError(f"unknown encoder architecture {arch!r}; choose one of {sorted(ARCHITECTURES)}")
    return ARCHITECTURES[arch](**kwargs)
