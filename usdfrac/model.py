"""The Point Transformer U-Net that turns a cloud of piece centroids into per-piece group probabilities.

After Zhao, Jiang, Jia, Torr, Koltun, "Point Transformer" (ICCV 2021), segmentation variant, as used by Kim, Park,
Lee, "Neural Clustering for Prefractured Mesh Generation" (SIGGRAPH Asia 2024): one point per Voronoi piece, the
requested number of groups concatenated to every point's input, a softmax over K group slots per point.

Read top to bottom:

1. `ModelConfig`: the shipped small configuration (`SMALL`) and the paper's reference default (`REFERENCE`).
2. Neighbourhoods, computed OUTSIDE the network with scipy's k-d tree, once per level: farthest point sampling from
   a canonical start (the point farthest from the centroid, so nothing depends on point order), kNN within each
   level, kNN grouping for the down transitions and 3-NN inverse-distance weights for the up transitions. Point
   counts are clamped and short neighbourhoods masked, so clouds of 1 point work. Clouds of any size are packed one
   after another (offsets), like Pointcept's point_transformer_seg.py.
3. The blocks, named after the paper: PointTransformerLayer, PointTransformerBlock (residual), TransitionDown,
   TransitionUp, and the U-Net with a per-point head over `k_max` slots masked to the requested K (optionally
   modulated per sample by a random latent, `ModelConfig.latent_dim`, or by an impact, `impact_conditioning`,
   whose count head picks each seed's impact among candidates; the shipped weights have neither).
   LayerNorm everywhere a BatchNorm sat in the reference: one small cloud per batch must work.
4. Checkpoints: config + weights; `load_model` verifies the SHA-256 recorded in the model card (`model.json`) beside
   the weights and raises `ModelLoadError` on any mismatch, never falling back silently.
5. `group_probabilities`: what `usdfrac.cluster` calls for `clustering = neural`: per piece, the distribution to
   sample its group from, softmax(logits / T) with the temperature T calibrated on validation shapes at export.
"""
from __future__ import annotations

import dataclasses
import functools
import json
import logging
from dataclasses import dataclass
from importlib import resources
from pathlib import Path
from typing import Sequence

import numpy as np
import torch
import torch.nn as nn
import torch.nn.functional as F
from scipy.spatial import cKDTree

from .features import (FEATURE_NAMES, IMPACT_FEATURES, ObjectPieces, draw_impact, face_weights,
                       features_from_fracture, impact_features, object_frame)
from .report import InputError, sha256_file

log = logging.getLogger(__name__)

CHECKPOINT_FORMAT = "usdfrac-model/1"
WEIGHTS_NAME = "model.pt"
CARD_NAME = "model.json"


# ----------------------------------------------------------------------------------------------------------------
# 1. configuration


@dataclass(frozen=True)
class ModelConfig:
    """Architecture of the U-Net. Level 0 holds every point; level l keeps about 1/strides[l] of level l-1."""

    features: tuple[str, ...]  # per-point input features besides the xyz and the group count (usdfrac.features)
    k_max: int = 32  # group slots of the head; a request for K uses the first K
    widths: tuple[int, ...] = (32, 64, 128, 256)  # channels per level
    blocks: tuple[int, ...] = (1, 2, 2, 2)  # PointTransformerBlocks per encoder level (after its TransitionDown)
    strides: tuple[int, ...] = (1, 4, 4, 4)  # down-sampling factor of each level (level 0 must be 1)
    neighbours: tuple[int, ...] = (8, 16, 16, 16)  # kNN size per level (attention and grouping)
    share_planes: int = 8  # channels that share one attention weight (vector attention with channel sharing)
    decoder_blocks: int = 1  # PointTransformerBlocks per decoder stage (after its TransitionUp)
    min_points: int = 4  # a level keeps at least this many points (or all of its parent's, if fewer)
    # How the requested K enters every point's input: "fraction" is K / k_max alone, as in the paper; "scales" adds
    # log K / log k_max and 1 / K, which keep small K (2, 3: where the weak spots show) far apart.
    group_count_encoding: str = "fraction"
    # A random latent z (one per sample) modulates the head's hidden layer (a gain and a shift per channel, FiLM):
    # different z give different labellings from one pass of the backbone. 0: no latent (one distribution per
    # piece, as in the paper).
    latent_dim: int = 0
    # Each sample's impact (usdfrac.features.IMPACT_FEATURES per piece, and the struck piece's backbone features)
    # modulates the head the same way, per piece: the network maps an impact to the fracture it gives, and a seed's
    # variety is the physics' own, from where it strikes.
    impact_conditioning: bool = False

    def __post_init__(self):
        n = len(self.widths)
        if not (len(self.blocks) == len(self.strides) == len(self.neighbours) == n):
            raise ValueError("widths, blocks, strides and neighbours need one entry per level")
        if self.strides[0] != 1:
            raise ValueError("level 0 keeps every point: strides[0] must be 1")
        if any(w % self.share_planes for w in self.widths):
            raise ValueError("every width must be a multiple of share_planes")
        if self.group_count_encoding not in GROUP_COUNT_CHANNELS:
            raise ValueError(f"group_count_encoding must be one of {sorted(GROUP_COUNT_CHANNELS)}")
        if self.latent_dim and self.impact_conditioning:
            raise ValueError("a model takes a random latent or an impact, not both")

    @property
    def in_features(self) -> int:
        return len(self.features)

    def to_dict(self) -> dict:
        return dataclasses.asdict(self)

    @classmethod
    def from_dict(cls, d: dict) -> ModelConfig:
        return cls(**{k: tuple(v) if isinstance(v, list) else v for k, v in d.items()})


GROUP_COUNT_CHANNELS = {"fraction": 1, "scales": 3}


def group_count_inputs(k: torch.Tensor, config: ModelConfig) -> torch.Tensor:
    """(n, channels) float32 encoding of each point's requested group count k (n,) (see ModelConfig)."""
    k = k.to(torch.float32)[:, None]
    if config.group_count_encoding == "fraction":
        return k / config.k_max
    return torch.cat([k / config.k_max, torch.log(k) / np.log(config.k_max), 1.0 / k], dim=1)


def small_config(features: Sequence[str], **overrides) -> ModelConfig:
    """The configuration sized for our clouds (about 30-2,000 pieces): 4 levels, widths 32-256."""
    return ModelConfig(features=tuple(features), **overrides)


def reference_config(features: Sequence[str], **overrides) -> ModelConfig:
    """The paper's default segmentation net (Pointcept's PointTransformerSeg50): 5 levels, widths 32-512."""
    base = dict(widths=(32, 64, 128, 256, 512), blocks=(1, 2, 3, 5, 2), strides=(1, 4, 4, 4, 4),
                neighbours=(8, 16, 16, 16, 16))
    return ModelConfig(features=tuple(features), **{**base, **overrides})


# ----------------------------------------------------------------------------------------------------------------
# 2. neighbourhoods (numpy + scipy, outside the network)


def farthest_point_sampling(xyz: np.ndarray, m: int) -> np.ndarray:
    """(m,) int64 indices into xyz (n, 3): greedy farthest points, starting at the point farthest from the centroid.

    The start depends only on the geometry, so the chosen *set* does not depend on the order of the points.
    """
    n = len(xyz)
    x, y, z = (np.ascontiguousarray(xyz[:, d], dtype=np.float64) for d in range(3))  # columns: faster updates
    chosen = np.empty(m, dtype=np.int64)
    chosen[0] = np.argmax((x - x.mean()) ** 2 + (y - y.mean()) ** 2 + (z - z.mean()) ** 2)
    dist = np.full(n, np.inf)  # (n,) squared distance to the chosen set
    for i in range(1, min(m, n)):
        c = chosen[i - 1]
        np.minimum(dist, (x - x[c]) ** 2 + (y - y[c]) ** 2 + (z - z[c]) ** 2, out=dist)
        chosen[i] = np.argmax(dist)
    return chosen


def _knn(tree: cKDTree, n_tree: int, queries: np.ndarray, k: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """k nearest tree points of each query, padded to k by repeating the nearest: (indices, distances, valid mask)."""
    kk = min(k, n_tree)
    dist, idx = tree.query(queries, k=kk)
    dist, idx = dist.reshape(len(queries), kk), idx.reshape(len(queries), kk)  # k=1 returns 1-d arrays
    valid = np.ones((len(queries), k), dtype=bool)
    if kk < k:
        pad = k - kk
        idx = np.concatenate([idx, np.repeat(idx[:, :1], pad, axis=1)], axis=1)
        dist = np.concatenate([dist, np.repeat(dist[:, :1], pad, axis=1)], axis=1)
        valid[:, kk:] = False
    return idx.astype(np.int64), dist, valid


def level_sizes(n: int, config: ModelConfig) -> list[int]:
    """Points per level for a cloud of n points: n // stride each level, clamped to [min_points, parent's count]."""
    sizes = [n]
    for stride in config.strides[1:]:
        parent = sizes[-1]
        sizes.append(min(parent, max(config.min_points, parent // stride)))
    return sizes


def neighbourhoods(xyz: np.ndarray, config: ModelConfig) -> list[dict[str, np.ndarray]]:
    """Everything the network needs to know about one cloud's geometry, level by level.

    xyz: (n, 3) float, n >= 1. Returns one dict per level l with (indices local to the cloud):
      xyz (n_l, 3) float32; knn (n_l, k_l) int64 and knn_valid (n_l, k_l) bool: neighbours within the level, self first;
      for l >= 1 (whose points are an FPS subset of level l-1's): group (n_l, k_l): each point's neighbours in level
      l-1 (padded by repetition, harmless for a max-pool); interp (n_{l-1}, 3) and interp_weight (n_{l-1}, 3): the 3
      nearest level-l points of every level-(l-1) point with inverse-distance weights (0 for padding), summing to 1.
    """
    xyz = np.asarray(xyz, dtype=np.float64)
    if xyz.ndim != 2 or xyz.shape[1] != 3 or len(xyz) == 0:
        raise ValueError(f"expected an (n, 3) cloud with n >= 1, got shape {xyz.shape}")
    levels = []
    points = xyz
    tree = cKDTree(points)
    for l, (size, k) in enumerate(zip(level_sizes(len(xyz), config), config.neighbours)):
        level = {}
        if l > 0:
            parent_points, parent_tree = points, tree
            points = parent_points[farthest_point_sampling(parent_points, size)]
            tree = cKDTree(points)
            level["group"], _, _ = _knn(parent_tree, len(parent_points), points, k)
            interp, dist, valid = _knn(tree, size, parent_points, 3)
            weight = np.where(valid, 1.0 / (dist + 1e-8), 0.0)
            level["interp"] = interp
            level["interp_weight"] = (weight / weight.sum(axis=1, keepdims=True)).astype(np.float32)
        level["xyz"] = points.astype(np.float32)
        level["knn"], _, level["knn_valid"] = _knn(tree, size, points, k)
        levels.append(level)
    return levels


@dataclass
class Level:
    """One level of a packed batch of clouds; every index points into the packed arrays (see `pack`)."""

    xyz: torch.Tensor  # (n, 3) float32
    batch: torch.Tensor  # (n,) int64: which cloud each point belongs to
    knn: torch.Tensor  # (n, k) int64
    knn_valid: torch.Tensor  # (n, k) bool
    group: torch.Tensor | None = None  # (n, k) int64 into the finer level
    interp: torch.Tensor | None = None  # (n_finer, 3) int64 into this level
    interp_weight: torch.Tensor | None = None  # (n_finer, 3) float32


def pack(clouds: list[list[dict[str, np.ndarray]]]) -> list[Level]:
    """Concatenate the neighbourhoods of several clouds into one batch, shifting indices by each cloud's offset."""
    n_levels = len(clouds[0])
    packed = []
    for l in range(n_levels):
        sizes = np.array([len(c[l]["xyz"]) for c in clouds])
        offsets = np.concatenate([[0], np.cumsum(sizes)[:-1]])
        fields = {"xyz": np.concatenate([c[l]["xyz"] for c in clouds]),
                  "batch": np.repeat(np.arange(len(clouds)), sizes),
                  "knn": np.concatenate([c[l]["knn"] + o for c, o in zip(clouds, offsets)]),
                  "knn_valid": np.concatenate([c[l]["knn_valid"] for c in clouds])}
        if l > 0:
            finer = np.concatenate([[0], np.cumsum([len(c[l - 1]["xyz"]) for c in clouds])[:-1]])
            fields["group"] = np.concatenate([c[l]["group"] + o for c, o in zip(clouds, finer)])
            fields["interp"] = np.concatenate([c[l]["interp"] + o for c, o in zip(clouds, offsets)])
            fields["interp_weight"] = np.concatenate([c[l]["interp_weight"] for c in clouds])
        packed.append(Level(**{k: torch.from_numpy(np.ascontiguousarray(v)) for k, v in fields.items()}))
    return packed


# ----------------------------------------------------------------------------------------------------------------
# 3. the network


class PointTransformerLayer(nn.Module):
    """Vector self-attention over each point's kNN (Zhao et al., eq. 3):

    y_i = Σ_j softmax_j( γ(φ(x_i) − ψ(x_j) + δ) ) ⊙ (α(x_j) + δ),   δ = θ(p_i − p_j)

    with q = φ, k = ψ, v = α linear; θ and γ small MLPs; γ outputs one weight per group of `share_planes` channels.
    (The reference code's sign convention: w = k_j − q_i + δ with δ from p_j − p_i; same family of functions.)
    """

    def __init__(self, dim: int, share_planes: int):
        super().__init__()
        self.share_planes = share_planes
        self.q, self.k, self.v = nn.Linear(dim, dim), nn.Linear(dim, dim), nn.Linear(dim, dim)
        # the reference normalises the 3-vector with BatchNorm; a per-point norm of 3 values would erase its scale
        self.pos = nn.Sequential(nn.Linear(3, 3), nn.ReLU(inplace=True), nn.Linear(3, dim))
        self.attn = nn.Sequential(nn.LayerNorm(dim), nn.ReLU(inplace=True), nn.Linear(dim, dim // share_planes),
                                  nn.LayerNorm(dim // share_planes), nn.ReLU(inplace=True),
                                  nn.Linear(dim // share_planes, dim // share_planes))

    def forward(self, x: torch.Tensor, level: Level) -> torch.Tensor:
        n, c = x.shape
        k, s = level.knn.shape[1], self.share_planes
        q, key, v = self.q(x), self.k(x), self.v(x)  # (n, c) each
        delta = self.pos(level.xyz[level.knn] - level.xyz[:, None])  # (n, k, c): θ(p_j − p_i)
        w = self.attn(key[level.knn] - q[:, None] + delta)  # (n, k, c/s)
        w = w.masked_fill(~level.knn_valid[:, :, None], float("-inf")).softmax(dim=1)  # (n, k, c/s) over neighbours
        y = (v[level.knn] + delta).view(n, k, s, c // s) * w[:, :, None]  # (n, k, s, c/s)
        return y.sum(dim=1).reshape(n, c)  # (n, c)


class PointTransformerBlock(nn.Module):
    """The residual block: linear → PointTransformerLayer → linear, with a skip connection."""

    def __init__(self, dim: int, share_planes: int):
        super().__init__()
        self.linear1, self.norm1 = nn.Linear(dim, dim, bias=False), nn.LayerNorm(dim)
        self.transformer, self.norm2 = PointTransformerLayer(dim, share_planes), nn.LayerNorm(dim)
        self.linear3, self.norm3 = nn.Linear(dim, dim, bias=False), nn.LayerNorm(dim)

    def forward(self, x: torch.Tensor, level: Level) -> torch.Tensor:
        y = F.relu(self.norm1(self.linear1(x)))  # (n, c)
        y = F.relu(self.norm2(self.transformer(y, level)))  # (n, c)
        y = self.norm3(self.linear3(y))  # (n, c)
        return F.relu(x + y)


class TransitionDown(nn.Module):
    """Level 0: a per-point linear. Deeper: FPS points (precomputed) gather their kNN in the finer level,
    concatenate the relative positions, linear + norm + ReLU, and max-pool over the neighbours."""

    def __init__(self, c_in: int, c_out: int, *, first: bool):
        super().__init__()
        self.first = first
        self.linear = nn.Linear(c_in if first else 3 + c_in, c_out, bias=False)
        self.norm = nn.LayerNorm(c_out)

    def forward(self, x: torch.Tensor, finer: Level | None, level: Level) -> torch.Tensor:
        if self.first:
            return F.relu(self.norm(self.linear(x)))  # (n, c_out)
        rel = finer.xyz[level.group] - level.xyz[:, None]  # (m, k, 3)
        y = F.relu(self.norm(self.linear(torch.cat([rel, x[level.group]], dim=-1))))  # (m, k, c_out)
        return y.max(dim=1).values  # (m, c_out)


class TransitionUp(nn.Module):
    """Coarsest level (c_out None): concatenate each point with a transform of its cloud's mean (the reference's
    global-mean trick). Otherwise: skip features of the finer level + 3-NN inverse-distance interpolation."""

    def __init__(self, c_in: int, c_out: int | None = None):
        super().__init__()
        self.coarsest = c_out is None
        if self.coarsest:
            self.linear1 = nn.Sequential(nn.Linear(2 * c_in, c_in), nn.LayerNorm(c_in), nn.ReLU(inplace=True))
            self.linear2 = nn.Sequential(nn.Linear(c_in, c_in), nn.ReLU(inplace=True))
        else:
            self.linear1 = nn.Sequential(nn.Linear(c_out, c_out), nn.LayerNorm(c_out), nn.ReLU(inplace=True))
            self.linear2 = nn.Sequential(nn.Linear(c_in, c_out), nn.LayerNorm(c_out), nn.ReLU(inplace=True))

    def forward(self, x: torch.Tensor, level: Level, *, skip: torch.Tensor | None = None,
                n_clouds: int = 1) -> torch.Tensor:
        if self.coarsest:
            total = x.new_zeros(n_clouds, x.shape[1]).index_add_(0, level.batch, x)  # (B, c)
            count = torch.bincount(level.batch, minlength=n_clouds).clamp_min(1)[:, None]  # (B, 1)
            mean = self.linear2(total / count)[level.batch]  # (n, c)
            return self.linear1(torch.cat([x, mean], dim=1))  # (n, c)
        coarse = self.linear2(x)  # (m, c_out)
        up = (coarse[level.interp] * level.interp_weight[:, :, None]).sum(dim=1)  # (n_finer, c_out)
        return self.linear1(skip) + up  # (n_finer, c_out)


class PointTransformerUNet(nn.Module):
    """Per-point group logits from piece centroids, features and the requested group count."""

    def __init__(self, config: ModelConfig, *, temperature: float = 1.0):
        super().__init__()
        self.config = config
        self.temperature = temperature  # of the sampling distribution softmax(logits / T), chosen on validation shapes
        widths, s = config.widths, config.share_planes
        c_in = 3 + config.in_features + GROUP_COUNT_CHANNELS[config.group_count_encoding]  # xyz, features, K
        self.encoder = nn.ModuleList()
        for l, (width, n_blocks) in enumerate(zip(widths, config.blocks)):
            down = TransitionDown(c_in if l == 0 else widths[l - 1], width, first=l == 0)
            self.encoder.append(nn.ModuleList([down] + [PointTransformerBlock(width, s) for _ in range(n_blocks)]))
        self.decoder = nn.ModuleList()
        for l, width in enumerate(widths):
            up = TransitionUp(width) if l == len(widths) - 1 else TransitionUp(widths[l + 1], width)
            blocks = [PointTransformerBlock(width, s) for _ in range(config.decoder_blocks)]
            self.decoder.append(nn.ModuleList([up] + blocks))
        self.head = nn.Sequential(nn.Linear(widths[0], widths[0]), nn.LayerNorm(widths[0]), nn.ReLU(inplace=True),
                                  nn.Linear(widths[0], config.k_max))
        if config.latent_dim:  # zero at first: a model fine-tuned from one without a latent starts as that model
            self.latent = nn.Linear(config.latent_dim, 2 * widths[0])
            nn.init.zeros_(self.latent.weight)
            nn.init.zeros_(self.latent.bias)
        if config.impact_conditioning:  # its last layer zero at first, for the same reason
            self.impact = nn.Sequential(nn.Linear(widths[0] + len(IMPACT_FEATURES), 64), nn.ReLU(inplace=True),
                                        nn.Linear(64, 2 * widths[0]))
            nn.init.zeros_(self.impact[2].weight)
            nn.init.zeros_(self.impact[2].bias)
            # How many groups the impact's fracture has on these pieces (0: the physics keeps none): a seed asked
            # for K draws candidate impacts and keeps one by this, so its impact follows p(impact | K).
            self.impact_count = nn.Sequential(nn.Linear(2 * widths[0] + 2, 64), nn.ReLU(inplace=True),
                                              nn.Linear(64, config.k_max + 1))

    def forward(self, features: torch.Tensor, group_count: torch.Tensor, levels: list[Level],
                latents: torch.Tensor | None = None, impacts: Impacts | None = None) -> torch.Tensor:
        """features (n, in_features) for the packed points of level 0; group_count (B,) int64, 1 <= K <= k_max;
        latents (S, B, latent_dim) for a model with a latent, or `impacts` for an impact-conditioned one: S samples
        per cloud from one pass of the backbone. Returns logits (n, k_max), or (S, n, k_max) with latents or
        impacts, -inf in the slots at or beyond each cloud's K."""
        return self.head_logits(self.backbone(features, group_count, levels), group_count, levels, latents, impacts)

    def backbone(self, features: torch.Tensor, group_count: torch.Tensor, levels: list[Level]) -> torch.Tensor:
        """(n, widths[0]) the features of level 0's points that the head reads."""
        n_clouds = len(group_count)
        k_of_point = group_count[levels[0].batch]  # (n,)
        x = torch.cat([levels[0].xyz, features, group_count_inputs(k_of_point, self.config)], dim=1)  # (n, c_in)
        skips = []
        for l, (down, *blocks) in enumerate(self.encoder):
            x = down(x, levels[l - 1] if l else None, levels[l])  # (n_l, c_l)
            for block in blocks:
                x = block(x, levels[l])
            skips.append(x)
        for l in reversed(range(len(self.decoder))):
            up, *blocks = self.decoder[l]
            if l == len(self.decoder) - 1:
                x = up(skips[l], levels[l], n_clouds=n_clouds)  # (n_L, c_L)
            else:
                x = up(x, levels[l + 1], skip=skips[l])  # (n_l, c_l)
            for block in blocks:
                x = block(x, levels[l])
        return x

    def count_logits(self, x: torch.Tensor, impacts: Impacts, levels: list[Level]) -> torch.Tensor:
        """(S, B, k_max + 1) logits of how many groups each impact's fracture gives (0: none kept), from the struck
        piece's features, the features of what its load reaches (weighted by exp(-(g/r)^2)), its radius and step."""
        batch, (samples, clouds) = levels[0].batch, impacts.struck.shape
        reach = impacts.features[..., 1:2]  # (S, n, 1)
        pooled = torch.zeros(samples, clouds, x.shape[1]).index_add_(1, batch, reach * x[None])
        pooled = pooled / torch.zeros(samples, clouds, 1).index_add_(1, batch, reach).clamp_min(1e-6)
        scalars = impacts.features[torch.arange(samples)[:, None], impacts.struck, 4:6]  # (S, B, 2)
        return self.impact_count(torch.cat([x[impacts.struck], pooled, scalars], dim=-1))

    def head_logits(self, x: torch.Tensor, group_count: torch.Tensor, levels: list[Level],
                    latents: torch.Tensor | None = None, impacts: Impacts | None = None) -> torch.Tensor:
        """The head on the backbone's features x (n, widths[0]); arguments and result as `forward`'s."""
        k_of_point = group_count[levels[0].batch]  # (n,)
        if latents is None and impacts is None:
            logits = self.head(x)  # (n, k_max); with a latent, that of z = 0
        else:
            hidden = self.head[1](self.head[0](x))  # (n, c_0): the head's hidden layer before its ReLU
            if impacts is not None:  # per piece: its impact features beside the struck piece's backbone features
                struck = x[impacts.struck][:, levels[0].batch]  # (S, n, c_0)
                modulation = self.impact(torch.cat([struck, impacts.features], dim=-1))
            else:
                modulation = self.latent(latents)[:, levels[0].batch]
            gain, shift = modulation.chunk(2, dim=-1)  # (S, n, c_0) each
            logits = self.head[3](F.relu(hidden * (1.0 + gain) + shift))  # (S, n, k_max)
        slots = torch.arange(self.config.k_max, device=logits.device)
        return logits.masked_fill(slots >= k_of_point[:, None], float("-inf"))  # (n, k_max) or (S, n, k_max)


@dataclass(frozen=True)
class Impacts:
    """S impacts per cloud of a packed batch: features (S, n, len(IMPACT_FEATURES)) float32 per point
    (usdfrac.features.impact_features), struck (S, B) int64 the packed index of each cloud's struck piece."""

    features: torch.Tensor
    struck: torch.Tensor


IMPACT_CANDIDATES = 16  # impacts a seed draws before keeping one by how likely each gives the K asked for


@dataclass(frozen=True)
class ImpactCandidates:
    """Each seed's candidate impacts for one cloud, seed after seed, and the uniform per seed that picks one
    (`pick_impacts`). `impacts` holds what the count head reads: their features without the load (NaN there), and
    struck (S * M, 1); `drawn` (S * M, 5) each one's point, radius and diffusion step, from which the chosen ones'
    full features are computed on `pieces`."""

    impacts: Impacts
    drawn: np.ndarray
    uniforms: np.ndarray
    pieces: ObjectPieces

    @classmethod
    def of(cls, drawn: np.ndarray, uniforms: np.ndarray, pieces: ObjectPieces) -> "ImpactCandidates":
        features = [impact_features(pieces, row[:3], row[3], row[4], load=False) for row in drawn]
        struck = [[pieces.nearest(row[:3])] for row in drawn]
        return cls(Impacts(torch.from_numpy(np.stack(features)), torch.tensor(struck, dtype=torch.int64)),
                   np.asarray(drawn, np.float64), np.asarray(uniforms, np.float64), pieces)


def seed_impacts(seeds: Sequence[int], triangles: np.ndarray, pieces: ObjectPieces, *,
                 candidates: int = IMPACT_CANDIDATES) -> ImpactCandidates:
    """`candidates` impacts per seed for one cloud, from each seed's own stream (not the one its draws use), drawn
    as the ground truth draws them (usdfrac.features.draw_impact); triangles (t, 3, 3) and pieces in the object's
    frame (usdfrac.features.object_frame)."""
    drawn, uniforms, weights = [], [], face_weights(triangles)
    for seed in seeds:
        rng = np.random.default_rng([seed, IMPACT_STREAM])
        for _ in range(candidates):
            point, radius, step = draw_impact(rng, triangles, weights=weights)
            drawn.append([*point, radius, step])
        uniforms.append(rng.random())
    return ImpactCandidates.of(np.array(drawn, np.float64), np.array(uniforms), pieces)


def pick_impacts(model: PointTransformerUNet, x: torch.Tensor, levels: list[Level], candidates: ImpactCandidates,
                 group_count: int) -> Impacts:
    """Per seed, one of its candidate impacts, drawn with probability ~ the model's p(K | impact): the impacts then
    follow p(impact | K), as the ground truth's impacts with K groups do. A seed whose candidates all look unlikely
    to give K takes them alike. Only the chosen ones' load is diffused."""
    seeds = len(candidates.uniforms)
    per_seed = len(candidates.drawn) // seeds
    p = model.count_logits(x, candidates.impacts, levels).softmax(dim=-1)[:, 0, group_count].detach().double()
    p = p.numpy().reshape(seeds, per_seed) + 1e-12
    cumulative = np.cumsum(p, axis=1)
    chosen = np.minimum((cumulative < candidates.uniforms[:, None] * cumulative[:, -1:]).sum(axis=1), per_seed - 1)
    rows = np.arange(seeds) * per_seed + chosen
    features = [impact_features(candidates.pieces, d[:3], d[3], d[4]) for d in candidates.drawn[rows]]
    return Impacts(torch.from_numpy(np.stack(features)), candidates.impacts.struck[torch.from_numpy(rows)])


IMPACT_STREAM = 0x1A7F  # a seed's impacts come from numpy's SeedSequence([seed, IMPACT_STREAM])


def seed_latent(seed: int, latent_dim: int) -> np.ndarray:
    """(latent_dim,) float32: a seed's latent z ~ N(0, I), from its own stream (not the one its draws use)."""
    return np.random.default_rng([seed, LATENT_STREAM]).standard_normal(latent_dim).astype(np.float32)


LATENT_STREAM = 0x1A7E  # a seed's latent comes from numpy's SeedSequence([seed, LATENT_STREAM])


def predict(model: PointTransformerUNet, xyz: np.ndarray, features: np.ndarray, group_count: int, *,
            temperature: float | None = None, seeds: Sequence[int] | None = None,
            impacts: ImpactCandidates | None = None) -> np.ndarray:
    """(n, group_count) float64 probabilities softmax(logits / T) for one cloud: xyz (n, 3) unit-cube frame,
    features (n, F); T defaults to the model's calibrated sampling temperature. With `seeds`, (S, n, group_count):
    one distribution per seed, from the seed's latent (`seed_latent`) or, for an impact-conditioned model, its
    impact (`impacts`: the seeds' candidates from `seed_impacts`, required); a model with neither
    gives every seed the same one."""
    temperature = model.temperature if temperature is None else temperature
    if not 1 <= group_count <= model.config.k_max:
        raise ValueError(f"the model handles 1 to {model.config.k_max} groups, {group_count} were requested")
    if model.config.impact_conditioning and seeds is not None and impacts is None:
        raise ValueError("an impact-conditioned model needs an impact per seed")
    levels = pack([neighbourhoods(xyz, model.config)])
    latent = bool(model.config.latent_dim) and seeds is not None
    latents = (torch.from_numpy(np.stack([seed_latent(s, model.config.latent_dim) for s in seeds]))[:, None]
               if latent else None)  # (S, 1, d)
    with torch.no_grad():
        k = torch.tensor([group_count])
        x = model.backbone(torch.from_numpy(np.asarray(features, dtype=np.float32)), k, levels)
        chosen = None
        if model.config.impact_conditioning and seeds is not None:
            chosen = pick_impacts(model, x, levels, impacts, group_count)
        logits = model.head_logits(x, k, levels, latents, chosen)  # (n, k_max) or (S, n, k_max)
        probs = (logits[..., :group_count] / temperature).softmax(dim=-1)  # (n, K) or (S, n, K)
    probs = probs.double().numpy()
    if seeds is not None and not (latent or chosen is not None):
        probs = np.broadcast_to(probs, (len(seeds), *probs.shape))
    return probs


# ----------------------------------------------------------------------------------------------------------------
# 4. checkpoints


class ModelLoadError(InputError):
    """The model weights are missing, corrupt, or do not match their model card (exit code 2)."""


def save_model(model: PointTransformerUNet, path: Path) -> str:
    """Write config, sampling temperature and weights to path; returns the file's SHA-256 (for the model card)."""
    path = Path(path)
    state = {k: v.detach().cpu().clone() for k, v in model.state_dict().items()}
    torch.save({"format": CHECKPOINT_FORMAT, "config": model.config.to_dict(), "temperature": model.temperature,
                "state_dict": state}, path)
    return sha256_file(path)


def load_model(path: Path | str, *, card: Path | str | None = None) -> PointTransformerUNet:
    """Load weights, verifying their SHA-256 against the model card (default: model.json beside the weights).

    Raises ModelLoadError on a missing card, a checksum mismatch, an unreadable file or a config that disagrees.
    """
    path = Path(path)
    card = Path(card) if card is not None else path.with_name(CARD_NAME)
    try:
        meta = json.loads(card.read_text())
        expected = meta["sha256"]
    except (OSError, ValueError, KeyError) as exc:
        raise ModelLoadError(f"cannot read the model card {card}: {exc}") from exc
    try:
        actual = sha256_file(path)
    except OSError as exc:
        raise ModelLoadError(f"cannot read the model weights {path}: {exc}") from exc
    if actual != expected:
        raise ModelLoadError(f"checksum mismatch for {path}: the card {card.name} records {expected[:12]}…, "
                             f"the file is {actual[:12]}… (corrupt or replaced weights)")
    try:
        ckpt = torch.load(path, map_location="cpu", weights_only=True)
        if ckpt.get("format") != CHECKPOINT_FORMAT:
            raise ValueError(f"unknown checkpoint format {ckpt.get('format')!r}")
        config = ModelConfig.from_dict(ckpt["config"])
        unknown = sorted(set(config.features) - set(FEATURE_NAMES))
        if unknown:
            raise ValueError(f"the weights take input features this usdfrac cannot compute: {unknown}")
        model = PointTransformerUNet(config, temperature=float(ckpt["temperature"]))
        model.load_state_dict(ckpt["state_dict"])
    except Exception as exc:  # torch raises many unrelated types on a bad file; all mean "unusable weights"
        raise ModelLoadError(f"cannot load the model weights {path}: {exc}") from exc
    if "config" in meta and ModelConfig.from_dict(meta["config"]) != config:
        raise ModelLoadError(f"the model card {card} describes a different architecture than {path}")
    model.eval()
    return model


@functools.lru_cache(maxsize=1)
def shipped_model() -> PointTransformerUNet:
    """The model shipped in usdfrac/model/ (loaded once per process, never downloaded)."""
    folder = resources.files("usdfrac") / "model"
    with resources.as_file(folder / WEIGHTS_NAME) as weights, resources.as_file(folder / CARD_NAME) as card:
        return load_model(weights, card=card)


def shipped_checksum() -> str:
    """SHA-256 of the shipped weights, verified against the model card (part of usdfrac's cache key)."""
    shipped_model()  # verifies the file against the card, or raises ModelLoadError
    card = resources.files("usdfrac") / "model" / CARD_NAME
    return json.loads(card.read_text())["sha256"]


# ----------------------------------------------------------------------------------------------------------------
# 5. the runtime entry point


def group_probabilities(fracture, group_count: int, *, model: PointTransformerUNet | None = None,
                        threads: int = 1, temperature: float | None = None,
                        seeds: Sequence[int] | None = None) -> np.ndarray:
    """(n, group_count) float64: per piece of `fracture` (usdfrac.fracture.Fracture), the probability of each group.

    Rows sum to 1: the distribution to sample each piece's group from, softmax(logits / T) with the model's
    calibrated temperature T (see the model card) unless `temperature` is given (a sampler that smooths its draws
    wants a warmer T than independent draws do). Deterministic (the caller samples per seed). With `seeds`,
    (S, n, group_count): each seed's distributions, from its latent when the model has one (`predict`). Uses
    `threads` torch threads and restores the previous setting.
    """
    model = model if model is not None else shipped_model()
    xyz, features = features_from_fracture(fracture, model.config.features)
    previous = torch.get_num_threads()
    torch.set_num_threads(threads)
    try:
        model.eval()
        impacts = None
        if model.config.impact_conditioning and seeds is not None:
            impacts = seed_impacts(seeds, *object_frame(fracture))
        return predict(model, xyz, features, group_count, temperature=temperature, seeds=seeds, impacts=impacts)
    finally:
        torch.set_num_threads(previous)
