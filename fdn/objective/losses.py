"""Self-supervised training losses of FisheyeDistanceNet (paper Sec. III).

Pure functions on torch tensors; the trainer (``fdn.training.train``) assembles them.
Every function is differentiable where the paper needs a gradient and never
produces NaN/inf in the forward value or the gradient for finite inputs.

Shapes: images ``[B, C, H, W]``, distances and per-pixel errors ``[B, 1, H, W]``,
masks ``[B, 1, H, W]`` (bool or float in {0, 1}; anything non-zero is valid).

Ego mask representation (paper Sec. "Masking Static Pixels and Ego Mask").
``photometric_error(..., valid=M)`` returns the per-pixel error with every pixel
outside the ego mask M_{t->t'} replaced by the constant sentinel
``INVALID_ERROR`` (finite, far above any photometric error of images in [0, 1],
which is at most 1, and carrying no gradient). This composes with the rest:

* ``min_reprojection`` (Eq. 8 bottom) then picks a valid source wherever one
  exists; a pixel invalid for every source keeps the sentinel;
* ``automask`` (Eq. 10) compares the minimum warped error with the identity
  error (at most 1), so a pixel invalid for every source gets omega = 0;
* ``is_valid_error`` recovers the mask ("some source valid") from the error;
* ``percentile_clip`` ignores sentinel pixels when it computes the percentile
  and leaves them untouched;
* ``masked_mean`` averages only over a mask, so the sentinel never enters a
  loss value. Never take a plain ``.mean()`` of a masked error.

``reprojection_loss`` composes the steps in the right order for one target
frame (one of ^nL_p^f or ^nL_p^b of Eq. 13).
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence

import torch
import torch.nn.functional as F
from torch import Tensor

from fdn.nn import _ext

__all__ = [
    "INVALID_ERROR",
    "SSIM_C1",
    "SSIM_C2",
    "TERM_NAMES",
    "automask",
    "distance_consistency",
    "ground_bound",
    "is_valid_error",
    "masked_mean",
    "min_reprojection",
    "multiscale_total",
    "percentile_clip",
    "percentile_threshold",
    "photometric_error",
    "reprojection_loss",
    "smoothness_loss",
    "ssim",
]

#: Error given to pixels outside the ego mask (see the module docstring).
INVALID_ERROR: float = 1.0e4
SSIM_C1: float = 0.01**2
SSIM_C2: float = 0.03**2
#: Keys of one scale's terms in ``multiscale_total`` (Eq. 13).
TERM_NAMES: tuple[str, ...] = (
    "photometric_forward",
    "photometric_backward",
    "distance_consistency",
    "smoothness",
)


def _check_4d(name: str, x: Tensor) -> None:
    if not isinstance(x, Tensor) or x.dim() != 4:
        shape = tuple(x.shape) if isinstance(x, Tensor) else type(x).__name__
        raise ValueError(f"fdn.objective.losses: {name} must be a [B, C, H, W] tensor, got {shape}")


def _check_pair(where: str, a_name: str, a: Tensor, b_name: str, b: Tensor) -> None:
    """Both [B, C, H, W] and of the same shape, else a ValueError naming them."""
    _check_4d(a_name, a)
    _check_4d(b_name, b)
    if a.shape != b.shape:
        raise ValueError(f"fdn.objective.losses.{where}: {a_name} {tuple(a.shape)} and {b_name} {tuple(b.shape)} differ")


def _as_mask(name: str, mask: Tensor, like: Tensor) -> Tensor:
    """Bool mask broadcast to ``like``'s batch and spatial shape (1 channel)."""
    _check_4d(name, mask)
    if mask.shape[1] != 1:
        raise ValueError(f"fdn.objective.losses: {name} must have 1 channel, got shape {tuple(mask.shape)}")
    mask = mask != 0
    b, _, h, w = like.shape
    try:
        return mask.expand(b, 1, h, w)
    except RuntimeError as exc:
        raise ValueError(
            f"fdn.objective.losses: {name} of shape {tuple(mask.shape)} does not match {tuple(like.shape)}"
        ) from exc


def masked_mean(x: Tensor, mask: Tensor | None = None) -> Tensor:
    """Mean of ``x`` over the pixels where ``mask`` is true (scalar).

    ``mask`` broadcasts to ``x`` (e.g. ``[B,1,H,W]`` against ``[B,C,H,W]``).
    An empty mask gives 0 with a finite (zero) gradient. Masked-out entries of
    ``x`` are selected away with ``torch.where``, so even inf/NaN there (or the
    ``INVALID_ERROR`` sentinel) does not reach the value or the gradient of x.
    """
    if mask is None:
        return x.mean()
    mask = (mask != 0).expand_as(x) if mask.shape != x.shape else mask != 0
    total = torch.where(mask, x, torch.zeros((), dtype=x.dtype, device=x.device)).sum()
    count = mask.sum().clamp(min=1).to(x.dtype)
    return total / count


def _box_mean(padded: Tensor, window: int) -> Tensor:
    """``F.avg_pool2d(padded, window, stride=1)`` as a depthwise convolution with a constant kernel.

    Same values up to float rounding (1e-7); on CPU oneDNN's depthwise conv is ~4x
    faster than avg_pool2d with stride 1, forward + backward (profile of a training step).
    """
    channels = padded.shape[1]
    kernel = torch.full((channels, 1, window, window), 1.0 / (window * window), dtype=padded.dtype,
                        device=padded.device)
    return F.conv2d(padded, kernel, groups=channels)


def ssim(x: Tensor, y: Tensor, window: int = 3, mask: Tensor | None = None) -> Tensor:
    """Per-pixel SSIM map (Wang et al. 2004) as in monodepth2, ``[B, C, H, W]``.

    SSIM = (2 mu_x mu_y + C1)(2 sigma_xy + C2) / ((mu_x^2 + mu_y^2 + C1)(sigma_x^2 + sigma_y^2 + C2))
    with local statistics from a ``window`` x ``window`` mean filter on
    reflection-padded images (``ReflectionPad2d``: edge pixel not repeated),
    C1 = 0.01^2, C2 = 0.03^2 (intensities in [0, 1]). The value is not clamped.

    ``mask`` (``[B,1,H,W]``, optional) is the ego mask of Eq. (8),
    SSIM(I_t, I^, M): the local statistics are weighted means over the valid
    pixels of each window only (normalised convolution), so pixels outside the
    mask do not influence any valid pixel's SSIM. With an all-true mask this is
    exactly the unmasked SSIM. At pixels whose window holds no valid pixel the
    value is meaningless (but finite).
    """
    _check_pair("ssim", "x", x, "y", y)
    if window < 1 or window % 2 == 0:
        raise ValueError(f"fdn.objective.losses.ssim: window must be a positive odd integer, got {window}")
    pad = window // 2
    if min(x.shape[-2:]) <= pad:
        raise ValueError(f"fdn.objective.losses.ssim: image {tuple(x.shape[-2:])} too small for window {window}")

    def pool(t: Tensor) -> Tensor:
        return _box_mean(F.pad(t, (pad, pad, pad, pad), mode="reflect"), window)

    # One pooling call for all five statistics (fewer passes over memory).
    c = x.shape[1]
    stacked = torch.cat([x, y, x * x, y * y, x * y], dim=1)
    if mask is None:
        stats = pool(stacked)
    else:
        m = _as_mask("mask", mask, x).to(x.dtype)
        pooled = pool(torch.cat([stacked * m, m], dim=1))
        # weighted means over the valid pixels of each window (normalised convolution)
        stats = pooled[:, : 5 * c] / pooled[:, 5 * c :].clamp(min=1e-6)
    mu_x, mu_y, e_xx, e_yy, e_xy = stats.split(c, dim=1)
    var_x = e_xx - mu_x * mu_x
    var_y = e_yy - mu_y * mu_y
    cov_xy = e_xy - mu_x * mu_y
    numerator = (2 * mu_x * mu_y + SSIM_C1) * (2 * cov_xy + SSIM_C2)
    denominator = (mu_x * mu_x + mu_y * mu_y + SSIM_C1) * (var_x + var_y + SSIM_C2)
    return numerator / denominator


def photometric_error(
    target: Tensor,
    prediction: Tensor,
    alpha: float = 0.85,
    valid: Tensor | None = None,
) -> Tensor:
    """Per-pixel photometric error L~_p of Eq. (8), ``[B, 1, H, W]``.

    L~_p(I_t, I^) = alpha (1 - SSIM(I_t, I^, M)) / 2 + (1 - alpha) |I_t - I^|,
    both terms averaged over the colour channels, (1 - SSIM)/2 clamped to
    [0, 1] (monodepth2), alpha = 0.85.

    ``target`` I_t and ``prediction`` I^_{t'->t} (or the unwarped source I_{t'}
    for the identity error of Eq. 10): ``[B, C, H, W]``.
    ``valid``: the ego mask M_{t->t'} ``[B, 1, H, W]``. Where it is false the
    result is the constant ``INVALID_ERROR`` (no gradient), and the SSIM of
    valid pixels ignores invalid neighbours, so nothing about invalid pixels
    (their warped or target values) reaches the loss or its gradient.
    """
    _check_pair("photometric_error", "target", target, "prediction", prediction)
    if not 0.0 <= alpha <= 1.0:
        raise ValueError(f"fdn.objective.losses.photometric_error: alpha must be in [0, 1], got {alpha}")
    mask = None if valid is None else _as_mask("valid", valid, target)
    if _fused_applies(target, prediction):
        return _FusedPhotometricError.apply(target, prediction, mask, alpha)
    return _photometric_error_torch(target, prediction, alpha, mask)


def _photometric_error_torch(target: Tensor, prediction: Tensor, alpha: float, mask: Tensor | None) -> Tensor:
    """photometric_error in torch operations: the reference of the fused C++ kernel (and its fallback)."""
    if mask is not None:
        # Zero invalid pixels first so that inf/NaN there cannot reach the gradient.
        zero = torch.zeros((), dtype=target.dtype, device=target.device)
        target = torch.where(mask, target, zero)
        prediction = torch.where(mask, prediction, zero)
    dssim = ((1.0 - ssim(target, prediction, mask=mask)) / 2.0).clamp(0.0, 1.0).mean(1, keepdim=True)
    l1 = (target - prediction).abs().mean(1, keepdim=True)
    error = alpha * dssim + (1.0 - alpha) * l1
    if mask is not None:
        error = torch.where(mask, error, torch.full((), INVALID_ERROR, dtype=error.dtype, device=error.device))
    return error


def _fused_applies(target: Tensor, prediction: Tensor) -> bool:
    """Whether photometric_error runs as the fused C++ kernel (fdn/nn/csrc/photometric.cpp).

    It computes the gradient with respect to the prediction only, so a target that needs one
    (never in the objective: targets are images) takes the torch path, as do other devices,
    dtypes, a missing build and ``fdn.nn._ext.disabled()``.
    """
    if target.device.type != "cpu" or prediction.device.type != "cpu" or target.dtype != prediction.dtype:
        return False
    if target.dtype not in (torch.float32, torch.float64) or target.shape[-1] < 2 or target.shape[-2] < 2:
        return False
    if target.requires_grad and torch.is_grad_enabled():
        return False
    return _ext.available()


class _FusedPhotometricError(torch.autograd.Function):
    """photometric_error as torch.ops.fdn.photometric_error, with the kernel's explicit backward."""

    @staticmethod
    def forward(ctx, target: Tensor, prediction: Tensor, mask: Tensor | None, alpha: float) -> Tensor:  # type: ignore[override]
        ctx.save_for_backward(target, prediction, mask)
        ctx.alpha = alpha
        return torch.ops.fdn.photometric_error(target, prediction, mask, alpha, SSIM_C1, SSIM_C2, INVALID_ERROR)

    @staticmethod
    def backward(ctx, grad: Tensor) -> tuple[None, Tensor | None, None, None]:  # type: ignore[override]
        target, prediction, mask = ctx.saved_tensors
        grad_prediction = None
        if ctx.needs_input_grad[1]:
            grad_prediction = torch.ops.fdn.photometric_error_backward(grad, target, prediction, mask, ctx.alpha,
                                                                        SSIM_C1, SSIM_C2)  # fmt: skip
        return None, grad_prediction, None, None


def is_valid_error(error: Tensor) -> Tensor:
    """Bool mask of pixels whose error is not the ``INVALID_ERROR`` sentinel."""
    return error < 0.5 * INVALID_ERROR


def _stack_errors(name: str, errors: Sequence[Tensor]) -> Tensor:
    if len(errors) == 0:
        raise ValueError(f"fdn.objective.losses: {name} is empty")
    for i, e in enumerate(errors):
        _check_4d(f"{name}[{i}]", e)
        if e.shape[1] != 1 or e.shape != errors[0].shape:
            raise ValueError(
                f"fdn.objective.losses: {name}[{i}] has shape {tuple(e.shape)}, expected [B, 1, H, W] "
                f"like {name}[0] {tuple(errors[0].shape)}"
            )
    return torch.cat(list(errors), dim=1)


def min_reprojection(errors: Sequence[Tensor]) -> Tensor:
    """Per-pixel minimum over source frames, Eq. (8) bottom: min_{t'} L~_p.

    ``errors``: list of ``[B, 1, H, W]``, one per source frame t'. Returns
    ``[B, 1, H, W]``; the gradient flows to the minimising source only.
    """
    return _stack_errors("errors", errors).min(dim=1, keepdim=True).values


def automask(
    warped_errors: Sequence[Tensor],
    identity_errors: Sequence[Tensor],
    tie_noise: float = 0.0,
    generator: torch.Generator | None = None,
    identity_limit: float = 0.0,
    limit_where: Tensor | None = None,
) -> Tensor:
    """Static-pixel mask omega of Eq. (10), float {0, 1} ``[B, 1, H, W]``.

    omega = [ min_{t'} pe(I_t, I^_{t'->t}) < min_{t'} pe(I_t, I_{t'}) ]
    (Iverson bracket, strict: ties give 0, so an exactly static frame is
    ignored). ``warped_errors`` are ``photometric_error(I_t, I^_{t'->t}, valid=M)``
    (sentinel pixels lose the comparison, so a pixel invalid for every source
    gets 0); ``identity_errors`` are ``photometric_error(I_t, I_{t'})``.
    No gradient (it is a mask).

    ``tie_noise`` > 0 adds ``tie_noise * N(0, 1)`` to the identity errors before
    the comparison, as monodepth2 does (1e-5) to break ties; it is off by
    default, and reproducible with ``generator``.

    ``identity_limit`` > 0 removes a pixel only where the unwarped sources fit it
    this well too (its minimum identity error is below the limit): the pixels the
    paper means, which "do not change their appearance from one frame to the
    other" (a car at the ego's speed, the sky, a stopped ego), are still removed;
    a pixel that does change but is warped worse than not at all, typically a far
    surface whose distance is still far too small, counts and gets the gradient
    that corrects it. Eq. (10) alone removes such a pixel as long as it is wrong,
    so it never learns (issue 17's far-range trap). 0: Eq. (10) as it is.
    ``limit_where`` (bool ``[B, 1, H, W]``, optional): the pixels where the limit
    applies (elsewhere Eq. 10 alone); None: everywhere.
    """
    warped = min_reprojection(warped_errors).detach()
    identity = _stack_errors("identity_errors", identity_errors).detach()
    if identity.shape[0] != warped.shape[0] or identity.shape[2:] != warped.shape[2:]:
        raise ValueError(
            f"fdn.objective.losses.automask: identity errors {tuple(identity.shape)} do not match "
            f"warped errors {tuple(warped.shape)}"
        )
    identity = identity.min(dim=1, keepdim=True).values
    if tie_noise > 0:
        noise = torch.randn(identity.shape, generator=generator, dtype=identity.dtype, device="cpu")
        identity = identity + tie_noise * noise.to(identity.device)
    omega = warped < identity
    if identity_limit > 0:
        lifted = (identity >= identity_limit) & is_valid_error(warped)
        omega = omega | (lifted if limit_where is None else lifted & _as_mask("limit_where", limit_where, warped))
    return omega.to(warped.dtype)


def percentile_threshold(error: Tensor, valid: Tensor | None = None, q: float = 95.0) -> Tensor:
    """Per-image q-th percentile of ``error`` over valid pixels, ``[B]``, detached.

    Same definition as ``numpy.percentile(..., method="linear")`` over the
    pixels of each image where ``valid`` is true and the error is not the
    ``INVALID_ERROR`` sentinel (and finite). An image without such pixels gets +inf.
    ``error``: ``[B, 1, H, W]`` (any ``[B, ...]`` works).
    """
    if not 0.0 <= q <= 100.0:
        raise ValueError(f"fdn.objective.losses.percentile_threshold: q must be in [0, 100], got {q}")
    b = error.shape[0]
    flat = error.detach().reshape(b, -1)
    keep = is_valid_error(flat) & torch.isfinite(flat)
    if valid is not None:
        keep = keep & (valid != 0).expand_as(error).reshape(b, -1)
    ordered = torch.where(keep, flat, torch.full((), float("inf"), dtype=flat.dtype, device=flat.device))
    # sort in the input dtype (exact), interpolate in float64 like numpy
    ordered = ordered.sort(dim=1).values.to(torch.float64)
    n = keep.sum(dim=1)
    pos = (q / 100.0) * (n - 1).clamp(min=0).to(torch.float64)
    lo = pos.floor().long()
    hi = pos.ceil().long()
    a = ordered.gather(1, lo[:, None])[:, 0]
    c = ordered.gather(1, hi[:, None])[:, 0]
    frac = pos - lo.to(pos.dtype)
    value = torch.where(hi > lo, a + (c - a) * frac, a)
    value = torch.where(n > 0, value, torch.full_like(value, float("inf")))
    return value.to(error.dtype)


def percentile_clip(error: Tensor, valid: Tensor | None = None, q: float = 95.0) -> Tensor:
    """Outlier clipping of the photometric loss (paper Sec. III-A, after Eq. 8).

    "Clip the photometric loss values to a 95th percentile. Zero gradient is
    obtained for errors larger than 95%": per image, the q-th percentile tau of
    the (detached) error over the valid pixels is computed with
    ``percentile_threshold``; every valid pixel with error > tau is **clamped**
    to the constant tau (so it still counts in the mean, with value tau, but
    has exactly zero gradient); pixels with error <= tau are unchanged (full
    gradient). Invalid pixels (``valid`` false or the sentinel) pass through
    unchanged and must be masked out by the caller (``masked_mean``).

    ``error``: ``[B, 1, H, W]``; ``valid``: ``[B, 1, H, W]`` or None. Compute the
    percentile over the pixels that enter the loss (ego mask and automask).
    """
    tau = percentile_threshold(error, valid, q).view(-1, *([1] * (error.dim() - 1)))
    clip = (error > tau) & is_valid_error(error)
    if valid is not None:
        clip = clip & (valid != 0)
    return torch.where(clip, tau.expand_as(error), error)


def _counted(error: Tensor, count: Tensor | None) -> Tensor:
    """The error where ``count`` holds, the sentinel (no gradient) elsewhere."""
    if count is None:
        return error
    return torch.where(_as_mask("count", count, error), error, torch.full_like(error, INVALID_ERROR))


def reprojection_loss(
    target: Tensor,
    warped: Sequence[Tensor],
    valid: Sequence[Tensor | None] | None = None,
    sources: Sequence[Tensor] | None = None,
    alpha: float = 0.85,
    clip_percentile: float | None = 95.0,
    counts: Sequence[Tensor | None] | None = None,
    automask_identity_limit: float = 0.0,
    automask_limit_where: Tensor | None = None,
) -> tuple[Tensor, dict[str, Tensor]]:
    """Photometric term of one target frame: Eq. (8) with Eq. (10) and clipping.

    ``target`` I_t ``[B,C,H,W]``; ``warped`` the reconstructions I^_{t'->t}
    (one per source t'), ``valid`` their ego masks M_{t->t'} ``[B,1,H,W]`` (or
    None); ``sources`` the unwarped source frames I_{t'} for the static-pixel
    mask omega (None: no automask); ``counts`` (optional, one ``[B,1,H,W]`` bool or
    None per source) where each source may count at all: elsewhere its warped and
    its identity error are the sentinel. Unlike ``valid`` it is applied to the
    finished error, so it does not change the SSIM window of a neighbouring pixel
    (a choice of sources, not a hole in the warp). ``automask_identity_limit``,
    ``automask_limit_where``: omega's ``identity_limit`` and ``limit_where`` (:func:`automask`). Steps: per-source error with ego mask,
    per-pixel minimum over sources, omega, percentile clipping over the pixels
    that count, mean over those pixels (0 if none).

    Returns the scalar loss and, for logging/visualisation (detached),
    ``error`` (minimum error before clipping, sentinel where invalid),
    ``mask`` (float, pixels that count) and ``automask`` (omega, or ones).
    """
    if valid is None:
        valid = [None] * len(warped)
    if len(valid) != len(warped):
        raise ValueError(
            f"fdn.objective.losses.reprojection_loss: {len(warped)} warped images but {len(valid)} masks"
        )
    if counts is None:
        counts = [None] * len(warped)
    if len(counts) != len(warped):
        raise ValueError(f"fdn.objective.losses.reprojection_loss: {len(warped)} warped images but "
                         f"{len(counts)} count masks")
    errors = [_counted(photometric_error(target, w, alpha, v), k) for w, v, k in zip(warped, valid, counts)]
    error = min_reprojection(errors)
    mask = is_valid_error(error)
    if sources is not None:
        if len(sources) != len(warped):
            raise ValueError(f"fdn.objective.losses.reprojection_loss: {len(warped)} warped images but "
                             f"{len(sources)} sources")
        identity = [_counted(photometric_error(target, s, alpha), k) for s, k in zip(sources, counts)]
        omega = automask(errors, identity, identity_limit=automask_identity_limit, limit_where=automask_limit_where)
        mask = mask & (omega > 0)
    else:
        omega = torch.ones_like(error)
    clipped = error if clip_percentile is None else percentile_clip(error, mask, clip_percentile)
    loss = masked_mean(clipped, mask)
    info = {"error": error.detach(), "mask": mask.to(error.dtype), "automask": omega.detach()}
    return loss, info


def smoothness_loss(distance: Tensor, image: Tensor, valid: Tensor | None = None) -> Tensor:
    """Edge-aware smoothness of the mean-normalised inverse distance, Eq. (11).

    L_s = |d_u D*| exp(-|d_u I|) + |d_v D*| exp(-|d_v I|), with
    D* = (1/D) / mean(1/D) (mean per image: shrinking the distance does not
    lower it, Wang et al. 2018), d_u, d_v forward differences between
    neighbouring pixels, |d I| averaged over the colour channels. Each
    direction's term is averaged over its pixel pairs (and the batch) and the
    two are added (monodepth2). Not decayed per scale (the caller passes the
    image at the distance map's resolution).

    ``distance`` ``[B,1,H,W]`` (> 0), ``image`` ``[B,C,H,W]`` same H, W.
    ``valid`` (optional ``[B,1,H,W]``, e.g. the fisheye image circle): the mean
    of 1/D is over valid pixels and only pairs of two valid pixels count.
    """
    _check_4d("distance", distance)
    _check_4d("image", image)
    if distance.shape[1] != 1 or distance.shape[0] != image.shape[0] or distance.shape[2:] != image.shape[2:]:
        raise ValueError(
            f"fdn.objective.losses.smoothness_loss: distance {tuple(distance.shape)} must be [B,1,H,W] "
            f"matching image {tuple(image.shape)}"
        )
    inverse = 1.0 / distance
    if valid is None:
        mean_inverse = inverse.mean(dim=(2, 3), keepdim=True)
        mask_u = mask_v = None
    else:
        m = _as_mask("valid", valid, distance)
        mean_inverse = (torch.where(m, inverse, torch.zeros_like(inverse)).sum(dim=(2, 3), keepdim=True)
                        / m.sum(dim=(2, 3), keepdim=True).clamp(min=1).to(inverse.dtype))
        inverse = torch.where(m, inverse, torch.zeros_like(inverse))
        mask_u = m[..., :, 1:] & m[..., :, :-1]
        mask_v = m[..., 1:, :] & m[..., :-1, :]
    # clamp, not '+ eps': keeps D* exactly invariant to scaling D (an empty mask gives 0 / tiny = 0)
    normalised = inverse / mean_inverse.clamp(min=torch.finfo(inverse.dtype).tiny)
    grad_du = (normalised[..., :, 1:] - normalised[..., :, :-1]).abs()
    grad_dv = (normalised[..., 1:, :] - normalised[..., :-1, :]).abs()
    image_du = (image[..., :, 1:] - image[..., :, :-1]).abs().mean(1, keepdim=True)
    image_dv = (image[..., 1:, :] - image[..., :-1, :]).abs().mean(1, keepdim=True)
    term_u = grad_du * torch.exp(-image_du)
    term_v = grad_dv * torch.exp(-image_dv)
    return masked_mean(term_u, mask_u) + masked_mean(term_v, mask_v)


def distance_consistency(sampled: Tensor, transformed: Tensor, valid: Tensor | None) -> Tensor:
    """One direction term of the cross-sequence distance consistency, Eq. (12).

    sum_{p_t} M_{t->t'} |D_{t->t'}(p_t) - D^_{t->t'}(p_t)|, normalised by the
    number of valid pixels (pooled over the batch), because the final objective
    is averaged over pixels (Sec. "Final Training Loss"). Metres.

    ``sampled`` D^_{t->t'}: the source distance map D^_{t'} bilinearly sampled
    at p^_{t'}; ``transformed`` D_{t->t'} = ||T_{t->t'} P_t||; ``valid`` the ego
    mask M_{t->t'}; all ``[B,1,H,W]`` (``fdn.geometry.warp.warp_distance`` returns them).
    No valid pixel: 0 with a zero (finite) gradient.
    """
    _check_pair("distance_consistency", "sampled", sampled, "transformed", transformed)
    mask = None if valid is None else _as_mask("valid", valid, sampled)
    return masked_mean((transformed - sampled).abs(), mask)


def ground_bound(distance: Tensor, limit: Tensor) -> Tensor:
    """Nothing lies under the road: mean over pixels of max(0, log D - log t), t the ground bound.

    ``distance`` D and ``limit`` t ``[B,1,H,W]``: t is where the pixel's ray meets the road
    plane (fdn.geometry.ground.ground_distance; inf where it never does, and there the term is
    0). Not a term of the paper: issue 17's lever ``loss.ground_bound`` against the
    "infinite-distance holes" of objects that move with the camera, whose lower parts a too-far
    distance puts under the road. In log space, so an excess costs the same at every distance;
    one-sided, so the road itself (D = t) and everything on it (D < t) cost nothing. Averaged
    over all pixels (pooled over the batch), the inactive ones included, so its weight does not
    depend on how many pixels break the bound.
    """
    _check_pair("ground_bound", "distance", distance, "limit", limit)
    finite = torch.isfinite(limit)
    safe = torch.where(finite, limit, torch.ones_like(limit)).clamp_min(1e-6)
    excess = torch.relu(distance.clamp_min(1e-6).log() - safe.log())  # no gradient on the plane itself
    return torch.where(finite, excess, torch.zeros_like(excess)).mean()


def multiscale_total(
    per_scale: Mapping[int, Mapping[str, Tensor]],
    beta: float = 0.001,
    gamma: float = 0.001,
    mean_over_scales: bool = False,
) -> tuple[Tensor, dict[str, Tensor]]:
    """Final objective, Eq. (13).

    L = sum_n L_n / 2^(n-1),  L_n = ^nL_p^f + ^nL_p^b + gamma ^nL_dc + beta ^nL_s,
    n = 1..4. ``per_scale`` maps the scale index s = n - 1 (0 = full
    resolution) to that scale's scalar terms, keys from ``TERM_NAMES``
    (``photometric_forward``, ``photometric_backward``, ``distance_consistency``,
    ``smoothness``); a missing term counts as 0 (ablations). Scale s is
    weighted 2^-s: 1, 1/2, 1/4, 1/8. ``mean_over_scales`` divides the sum by
    the number of scales ("averaged over scale", a constant factor).
    beta = gamma = 0.001 in the paper.

    Returns ``(total, logs)``: ``total`` differentiable; ``logs`` detached:
    ``loss``, ``L_n/scale{s}``, and each term averaged over the scales present.
    """
    if len(per_scale) == 0:
        raise ValueError("fdn.objective.losses.multiscale_total: per_scale is empty")
    total: Tensor | None = None
    logs: dict[str, Tensor] = {}
    sums: dict[str, Tensor] = {}
    counts: dict[str, int] = {}
    factors = {"photometric_forward": 1.0, "photometric_backward": 1.0,
               "distance_consistency": gamma, "smoothness": beta}
    for s in sorted(per_scale):
        if not isinstance(s, int) or isinstance(s, bool) or s < 0:
            raise ValueError(f"fdn.objective.losses.multiscale_total: scale key must be an int >= 0, got {s!r}")
        terms = per_scale[s]
        unknown = set(terms) - set(TERM_NAMES)
        if unknown:
            raise ValueError(
                f"fdn.objective.losses.multiscale_total: unknown term(s) {sorted(unknown)} at scale {s}; "
                f"expected {TERM_NAMES}"
            )
        level: Tensor | None = None
        for name, value in terms.items():
            if value.dim() != 0:
                raise ValueError(
                    f"fdn.objective.losses.multiscale_total: {name} at scale {s} must be a scalar, "
                    f"got shape {tuple(value.shape)}"
                )
            weighted = factors[name] * value
            level = weighted if level is None else level + weighted
            sums[name] = value.detach() if name not in sums else sums[name] + value.detach()
            counts[name] = counts.get(name, 0) + 1
        if level is None:
            continue
        logs[f"L_n/scale{s}"] = level.detach()
        contribution = level / (2.0**s)
        total = contribution if total is None else total + contribution
    if total is None:
        raise ValueError("fdn.objective.losses.multiscale_total: no terms given at any scale")
    if mean_over_scales:
        total = total / len(per_scale)
    for name, value in sums.items():
        logs[name] = value / counts[name]
    logs["loss"] = total.detach()
    return total, logs
