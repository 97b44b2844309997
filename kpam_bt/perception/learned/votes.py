"""Decoding the keypoint network's maps: 3D vote means and spreads, and the mankey integral regression.

Votes (this project's head). For keypoint k the network gives heatmap logits l_ki and offsets o_ki
at every output pixel i; pixel i's point x_i (camera frame, centroid-relative) votes v_ki = x_i + o_ki.
Over the support S (pixels on the object with valid depth) the weights are w_ki = softmax_S(l_k)_i, and

    p_k = sum_i w_ki v_ki,        Sigma_k = sum_i w_ki (v_ki - p_k)(v_ki - p_k)^T,

so a keypoint behind the visible surface is regressed in 3D, and Sigma_k is the spread of the votes.
Training minimises |p_k - p*_k| and the expected vote error sum_i w_ki |v_ki - p*_k|, which makes the
weights pick pixels that vote well and the spread grow where no pixel can.

Mankey (the baseline, Manuelli et al. sec. V): per keypoint a heatmap and a depth map over the whole
crop; (u, v) = sum_i w_ki g_i with g_i the pixel's normalised crop coordinate, depth = sum_i w_ki d_ki.
"""

from __future__ import annotations

import torch


def output_support(inputs: torch.Tensor, size: tuple[int, int]) -> tuple[torch.Tensor, torch.Tensor]:
    """The points x_i (B, 3, h, w) and the support S (B, h, w) bool at the output resolution.

    inputs: the keypoint network's input (B, 8, H, W) with H = 2 h (inputs.keypoint_input's channels);
    output pixel (r, c) reads input pixel (2 r, 2 c). A sample whose support is empty falls back to
    its valid pixels, then to every pixel, so that the softmax is always defined.
    """
    h, w = size
    stride_v, stride_u = inputs.shape[2] // h, inputs.shape[3] // w
    sub = inputs[:, :, ::stride_v, ::stride_u]
    xyz = sub[:, 5:8]
    valid = sub[:, 4] > 0.5
    support = (sub[:, 3] > 0.5) & valid
    empty = ~support.flatten(1).any(dim=1)
    support[empty] = valid[empty]
    empty = ~support.flatten(1).any(dim=1)
    support[empty] = True
    return xyz, support


def vote_weights(heat_logits: torch.Tensor, support: torch.Tensor) -> torch.Tensor:
    """w (B, P, h, w): softmax of the logits (B, P, h, w) over the support (B, h, w), 0 outside it."""
    logits = heat_logits.masked_fill(~support[:, None], float("-inf"))
    return torch.softmax(logits.flatten(2), dim=2).view_as(logits)


def vote_mean_and_spread(
    weights: torch.Tensor, votes: torch.Tensor
) -> tuple[torch.Tensor, torch.Tensor]:
    """p (B, P, 3) and Sigma (B, P, 3, 3) from weights (B, P, h, w) and votes (B, P, 3, h, w)."""
    w = weights.flatten(2)
    v = votes.flatten(3)
    mean = torch.einsum("bpi,bpci->bpc", w, v)
    d = v - mean[..., None]
    spread = torch.einsum("bpi,bpci,bpdi->bpcd", w, d, d)
    return mean, spread


def expected_vote_error(weights: torch.Tensor, votes: torch.Tensor, target: torch.Tensor) -> torch.Tensor:
    """sum_i w_ki |v_ki - p*_k| (B, P) for targets (B, P, 3)."""
    distance = torch.sqrt(((votes.flatten(3) - target[..., None]) ** 2).sum(dim=2) + 1e-12)
    return (weights.flatten(2) * distance).sum(dim=2)


def soft_argmax(heat_logits: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """(g (B, P, 2) as (u, v) in [0, 1] crop coordinates, w (B, P, h, w)): the integral of each heatmap's softmax.

    Output pixel (r, c) has centre g = ((c + 0.5) / w, (r + 0.5) / h).
    """
    h, w = heat_logits.shape[2:]
    weights = torch.softmax(heat_logits.flatten(2), dim=2).view_as(heat_logits)
    gu = (torch.arange(w, dtype=heat_logits.dtype) + 0.5) / w
    gv = (torch.arange(h, dtype=heat_logits.dtype) + 0.5) / h
    u = (weights.sum(dim=2) * gu).sum(dim=2)
    v = (weights.sum(dim=3) * gv).sum(dim=2)
    return torch.stack([u, v], dim=2), weights


def integral(weights: torch.Tensor, values: torch.Tensor) -> torch.Tensor:
    """sum_i w_ki d_ki (B, P) of a value map (B, P, h, w) under weights (B, P, h, w)."""
    return (weights * values).flatten(2).sum(dim=2)



def decode_votes(
    raw: torch.Tensor, inputs: torch.Tensor, count: int
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]:
    """(p, Sigma, w, votes) of the vote head's output (B, 4 P, h, w): P heatmap logits, then P x 3 offsets."""
    batch, _, h, w = raw.shape
    xyz, support = output_support(inputs, (h, w))
    votes = xyz[:, None] + raw[:, count:].reshape(batch, count, 3, h, w)
    weights = vote_weights(raw[:, :count], support)
    mean, spread = vote_mean_and_spread(weights, votes)
    return mean, spread, weights, votes


def decode_mankey(raw: torch.Tensor, count: int) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """(g (B, P, 2), relative depth (B, P), w) of the mankey head's output (B, 2 P, h, w): heatmaps, then depth maps."""
    g, weights = soft_argmax(raw[:, :count])
    return g, integral(weights, raw[:, count:]), weights


def mankey_points_C(
    g: torch.Tensor, depth: torch.Tensor, boxes: torch.Tensor, K: torch.Tensor, centroid_C: torch.Tensor, scale_per_m: float
) -> torch.Tensor:
    """Camera-frame points (B, P, 3) [m] of crop coordinates g with depths depth / scale_per_m relative to c_z.

    boxes: (B, 3) crop (u0, v0, side); a crop coordinate g is the pixel u = u0 + g side - 0.5, and
    p_C = ((u - cx) z / fx, (v - cy) z / fy, z).
    """
    u = boxes[:, None, 0] + g[..., 0] * boxes[:, None, 2] - 0.5
    v = boxes[:, None, 1] + g[..., 1] * boxes[:, None, 2] - 0.5
    z = centroid_C[:, None, 2] + depth / scale_per_m
    x = (u - K[:, None, 0, 2]) * z / K[:, None, 0, 0]
    y = (v - K[:, None, 1, 2]) * z / K[:, None, 1, 1]
    return torch.stack([x, y, z], dim=2)
