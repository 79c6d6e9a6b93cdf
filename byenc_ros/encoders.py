"""Point cloud encoder backbones of the paper (Fig. 3) and the SimCLR projection head.

Both backbones take (B, N, 6) XYZ+RGB batches and return the (B, 128) representation used for the
memory bank; the projection head (128 -> 256 -> 32) is used only by the contrastive loss. Point-wise
layers run channels-last as Linear on (B * N, C), which measured ~20 % faster on CPU than Conv1d(k=1).

PointNet's widest layer (128 -> 1024 per point, then BatchNorm and the max-pool) is never formed as a
(B, N, 1024) tensor with a gradient: `max_pooled_linear` takes the max of the matrix product in cache-sized
chunks and sends the gradient back only through each channel's winning point, and in training the
BatchNorm statistics of that layer come from the mean and covariance of its 128-wide input. The same
function and gradients as Linear -> BatchNorm1d -> max (to float rounding), 2-3x faster per step on CPU.
"""

from __future__ import annotations

import copy
import warnings
from collections.abc import Iterator, Sequence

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

    def forward(self, x: torch.Tensor, drop_last: int = 0) -> torch.Tensor:
        """(B, N, C) -> (B, N, out_dim); drop_last > 0 runs all but the last drop_last modules."""
        batch, count, channels = x.shape
        flat = x.reshape(batch * count, channels)
        for layer in self.layers[: len(self.layers) - drop_last]:
            flat = layer(flat)
        return flat.reshape(batch, count, -1)


POOL_CHUNK = 16
"""Clouds per matrix product in `max_pooled_linear`: 1024 x (16 * 256) products, one 2-D matmul each (a
broadcast batched matmul copies the weight when it requires grad), written into one reused buffer. A batch
of 128 took 83-102 ms (product + max) in one product, 44-50 ms in chunks of 16, 84-101 ms in chunks of 32
(2 cores)."""


def _chunked_products(hidden: torch.Tensor, weight: torch.Tensor, chunk: int) -> Iterator[tuple[slice, torch.Tensor]]:
    """(B, N, C) points, (O, C) weight -> (clouds, (O, clouds, N) product) for `chunk` clouds at a time, each
    product written into one reused buffer (valid until the next one)."""
    batch, count, channels = hidden.shape
    width = weight.shape[0]
    buffer = torch.empty(width, min(batch, chunk) * count, dtype=hidden.dtype, device=hidden.device)
    for first in range(0, batch, chunk):
        part = hidden[first : first + chunk]
        out = buffer[:, : len(part) * count]
        torch.mm(weight, part.reshape(-1, channels).T, out=out)
        yield slice(first, first + len(part)), out.view(width, len(part), count)


class _MaxPooledLinear(torch.autograd.Function):
    """max over points of hidden @ weight.T, and with `moments` also the mean and biased variance of
    hidden @ weight.T over all points (from hidden's mean and covariance: weighted = W Sigma); the max's
    gradient goes to the winning point of each channel only."""

    @staticmethod
    def forward(
        ctx: torch.autograd.function.FunctionCtx, hidden: torch.Tensor, weight: torch.Tensor, moments: bool
    ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        batch, count, channels = hidden.shape
        width = weight.shape[0]
        values = torch.empty(width, batch, dtype=hidden.dtype, device=hidden.device)
        winners = torch.empty(width, batch, dtype=torch.long, device=hidden.device)
        for clouds, product in _chunked_products(hidden, weight, POOL_CHUNK):
            values[:, clouds], winners[:, clouds] = product.max(dim=-1)
        mean = variance = input_mean = weighted = hidden.new_empty(0)
        if moments:
            flat = hidden.reshape(batch * count, channels)
            input_mean = flat.mean(dim=0)
            centred = flat - input_mean
            weighted = weight @ (centred.T @ centred / len(flat))
            mean, variance = weight @ input_mean, (weighted * weight).sum(dim=1)
        ctx.save_for_backward(hidden, weight, winners.T.contiguous(), input_mean, weighted)
        return values.T.contiguous(), mean, variance

    @staticmethod
    def backward(
        ctx: torch.autograd.function.FunctionCtx,
        grad: torch.Tensor,
        grad_mean: torch.Tensor | None,
        grad_variance: torch.Tensor | None,
    ) -> tuple[torch.Tensor | None, torch.Tensor | None, None]:
        hidden, weight, winners, input_mean, weighted = ctx.saved_tensors
        batch, count, channels = hidden.shape
        width, points = weight.shape[0], batch * count
        flat = hidden.reshape(points, channels)
        # rows[b, o]: the winning point of channel o in cloud b, as a row of the flattened (B * N, C) input
        rows = winners + torch.arange(batch, device=hidden.device).unsqueeze(1) * count
        with warnings.catch_warnings():
            warnings.filterwarnings("ignore", message="Sparse CSR tensor support is in beta")
            # (O, B * N) with one entry per cloud in each row: rows[:, o] ascend, so they are sorted columns
            per_channel = torch.sparse_csr_tensor(
                torch.arange(0, width * batch + 1, batch, device=hidden.device),
                rows.T.reshape(-1),
                grad.T.reshape(-1),
                (width, points),
                check_invariants=False,
            )
            grad_weight = per_channel @ flat
            flat_rows = rows.reshape(-1)
            order = torch.argsort(flat_rows, stable=True)
            row_starts = torch.zeros(points + 1, dtype=torch.long, device=hidden.device)
            row_starts[1:] = torch.bincount(flat_rows, minlength=points).cumsum(0)
            per_point = torch.sparse_csr_tensor(
                row_starts,
                torch.arange(width, device=hidden.device).repeat(batch)[order],
                grad.reshape(-1)[order],
                (points, width),
                check_invariants=False,
            )
            grad_hidden = per_point @ weight
        if input_mean.numel():
            # mean_o = w_o . mu and var_o = w_o^T Sigma w_o: d/dW = g_mean mu^T + 2 g_var (W Sigma), and
            # d/dh_m = W^T g_mean / M + (2 / M) W^T diag(g_var) W (h_m - mu)
            grad_mean = weight.new_zeros(width) if grad_mean is None else grad_mean
            grad_variance = weight.new_zeros(width) if grad_variance is None else grad_variance
            grad_weight += torch.outer(grad_mean, input_mean) + 2.0 * grad_variance.unsqueeze(1) * weighted
            spread = weight.T @ (grad_variance.unsqueeze(1) * weight) * (2.0 / points)
            grad_hidden.addmm_(flat, spread)
            grad_hidden += (weight.T @ grad_mean) / points - input_mean @ spread
        return grad_hidden.reshape(batch, count, channels), grad_weight, None


INFERENCE_POOL_BYTES = 1 << 21
"""Bytes of the product block of `max_pooled_linear` without a gradient (at least one cloud): the 2 MB L2.
1024 x 256-point products took 0.5 ms per cloud in blocks of 1-2 clouds, 0.8 through the training path
(16-cloud blocks of 16 MB, the winners' indices kept), batch 32, load 3.7."""


def max_pooled_linear(hidden: torch.Tensor, weight: torch.Tensor) -> torch.Tensor:
    """(B, N, C) points, (O, C) weight -> (B, O): the max over points of a bias-free Linear's output.

    Without a gradient to compute, the max of each cache-sized block of the product (no winners kept)."""
    if torch.is_grad_enabled() and (hidden.requires_grad or weight.requires_grad):
        return _MaxPooledLinear.apply(hidden, weight, False)[0]
    batch, count, _ = hidden.shape
    width = weight.shape[0]
    values = torch.empty(batch, width, dtype=hidden.dtype, device=hidden.device)
    chunk = max(1, INFERENCE_POOL_BYTES // (width * count * hidden.element_size()))
    for clouds, product in _chunked_products(hidden, weight, chunk):
        values[clouds] = product.amax(dim=-1).T
    return values


def max_pooled_linear_norm(hidden: torch.Tensor, linear: nn.Linear, norm: nn.BatchNorm1d) -> torch.Tensor:
    """(B, N, C) -> (B, O): max over points of norm(linear(hidden)), as BatchNorm1d computes it in train
    mode (batch statistics over all points; running statistics updated the same way) or in eval mode.

    A BatchNorm is a per-channel affine map with the sign of its weight, so the max of its output is the
    norm of the max of sign * linear(hidden)."""
    sign = torch.where(norm.weight < 0, -1.0, 1.0).detach()
    maxima, signed_mean, variance = _MaxPooledLinear.apply(hidden, linear.weight * sign.unsqueeze(1), norm.training)
    if norm.training:
        with torch.no_grad():
            norm.num_batches_tracked.add_(1)
            factor = 1.0 / float(norm.num_batches_tracked) if norm.momentum is None else norm.momentum
            points = hidden.shape[0] * hidden.shape[1]
            norm.running_mean.lerp_(sign * signed_mean, factor)
            norm.running_var.lerp_(variance * points / max(points - 1, 1), factor)
    else:
        signed_mean, variance = sign * norm.running_mean, norm.running_var
    return norm.weight.abs() * torch.rsqrt(variance + norm.eps) * (maxima - signed_mean) + norm.bias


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
        return self.global_mlp(torch.relu(self.pooled_features(points)))

    def pooled_features(self, points: torch.Tensor) -> torch.Tensor:
        """(B, N, 6) -> (B, 1024): the point MLP's output max-pooled over the points (before its ReLU),
        through `max_pooled_linear_norm` (or `max_pooled_linear` once the BatchNorm is folded)."""
        last = self.point_mlp.layers[-1]
        if isinstance(last, nn.BatchNorm1d):
            return max_pooled_linear_norm(self.point_mlp(points, drop_last=2), self.point_mlp.layers[-2], last)
        return max_pooled_linear(self.point_mlp(points, drop_last=1), last.weight) + last.bias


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
