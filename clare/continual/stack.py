"""All of one layer's discriminators in one storage, scored together (paper Eq. 4 and 8, Alg. 2).

Scored one by one, J autoencoders cost J chains of small matrix products, and at hundreds of stages
that chain, not the base policy, would dominate an act. Here the discriminators' weights live in one
flat tensor. It is their storage: ``adopt`` makes every discriminator's parameters and statistics
views of it, so training, loading and statistics write into it directly. It is laid out so that one
matrix product per observation reads the wide, memory-bound part of every autoencoder, its first and
its last linear. With W_j, b_j the last linear's weight and bias and h_j its input:

    e_j(x)^2 = ||x - b_j - W_j h_j||^2
             = ||x||^2 - 2 x.b_j + ||b_j||^2 - 2 (W_j^T x).h_j + 2 (W_j^T b_j).h_j + h_j^T W_j^T W_j h_j

``x @ panel`` gives the first linear's pre-activations, W_j^T x and x.b_j for every j at once. The
narrow middle layers and a few constants per discriminator (W_j^T b_j, W_j^T W_j, ||b_j||^2) finish
it without building a reconstruction. The constants are cached against the storage's version
counter, which every view shares, so an in-place write anywhere (an optimizer step, a
``load_state_dict``, a statistic) makes the next call recompute them.

The expansion cancels, and it rounds differently from ``Discriminator.error``. ``scores`` therefore
also returns, per discriminator and sample, a bound on the difference between the two results, both
computed in the same precision. The bound comes from standard forward error analysis (gamma_n =
n u / (1 - n u), every |W||h| bounded by norms) and is then doubled. ``certify`` uses it as a
certificate. If a discriminator's batched error minus its bound exceeds the smallest batched error
plus its bound, that discriminator cannot be the per-discriminator argmin. Where a single candidate
remains, the decision is certain. Where several remain (nearly tied errors), the discriminators
compute their own errors, so the argmin is exactly the one routing each discriminator alone gives.
"""

from __future__ import annotations

import ctypes
import math
from collections.abc import Sequence
from dataclasses import dataclass, field

import torch
from torch import nn

from clare.continual import native
from clare.continual.discriminators import Discriminator, effective_std, near_constant

SAFETY = 2.0  # the bound is doubled: second-order terms of the analysis are left out


def unit_roundoff(dtype: torch.dtype, device: torch.device) -> float:
    """The unit roundoff of ``dtype``'s arithmetic, coarser where float32 matrix products may run
    in TF32 or bfloat16 (``torch.set_float32_matmul_precision``, ``allow_tf32`` on CUDA)."""
    u = torch.finfo(dtype).eps / 2
    if dtype == torch.float32:
        precision = torch.get_float32_matmul_precision()
        if device.type == "cuda" and torch.backends.cuda.matmul.allow_tf32:
            precision = "high" if precision == "highest" else precision
        u = max(u, {"highest": u, "high": 2.0**-11, "medium": 2.0**-8}[precision])
    return u


def spectral_norm(m: torch.Tensor) -> torch.Tensor:
    """The largest singular value of each matrix of m (J, r, c), from the largest eigenvalue of the
    smaller Gram matrix: for this module's tall, narrow matrices a few times faster than an SVD, and in
    float64 as accurate as any bound here needs."""
    gram = m.transpose(1, 2) @ m if m.shape[1] >= m.shape[2] else m @ m.transpose(1, 2)
    return torch.linalg.eigvalsh(gram)[:, -1].clamp_min(0.0).sqrt()


def gamma(n: int, u: float) -> float:
    """The classical bound n u / (1 - n u) on the relative rounding of an n-term dot product."""
    return n * u / (1 - n * u) if n * u < 1 else math.inf


def _small_products(
    weight: torch.Tensor, spread: tuple[torch.Tensor, ...], h: torch.Tensor, bias: torch.Tensor | None = None
) -> torch.Tensor:
    """``weight[j] @ h[n, j] (+ bias[j])`` for every n and j: (J, out, in) with (N, J, in) gives (N, J, out).

    ``spread`` is ``weight`` laid out as (in, J, out), contiguous, and its ``in`` slices (``_spread``).
    At a few rows ``bmm``'s fixed cost per matrix dominates (about 0.1-0.3 us each, so 50-450 us at
    500-2,000 discriminators on this project's CPU). There a narrow input (at most 4 columns) runs as
    one multiply-add per column over all discriminators, and a single row through a wide square product
    (W^T W) as one broadcast product summed over ``in``; everything else stays with ``bmm``, faster
    there. Each is a dot product of ``in`` terms (and the bias) in some order, which the bounds of
    ``StackedDiscriminators.scores`` cover whatever the order (gamma(in + 1, u)).
    """
    rows, outer, inner = h.shape[0], weight.shape[1], weight.shape[2]
    if rows <= 16 and inner <= 4:
        columns = h[..., None].unbind(-2)  # (N, J, 1) each
        out = torch.mul(columns[0], spread[1]) if bias is None else torch.addcmul(bias, columns[0], spread[1])
        for i in range(1, inner):
            out.addcmul_(columns[i], spread[i + 1])
        return out
    if rows == 1 and inner * outer >= 256:  # summed over the outermost axis: whole rows at a time
        out = (h.permute(2, 0, 1).contiguous()[..., None] * spread[0][:, None]).sum(0)
        return out if bias is None else out.add_(bias)
    if bias is None:
        return torch.bmm(h.transpose(0, 1), weight.transpose(1, 2)).transpose(0, 1)
    return torch.baddbmm(bias[:, None], h.transpose(0, 1), weight.transpose(1, 2)).transpose(0, 1)


def _spread(weight: torch.Tensor) -> tuple[torch.Tensor, ...]:
    """A (J, out, in) weight as ``_small_products`` reads it: (in, J, out) contiguous, then its slices."""
    spread = weight.permute(2, 0, 1).contiguous()
    return (spread, *spread.unbind(0))


@dataclass
class _Constants:
    """What ``scores`` needs besides the weights, derived from them at storage version ``version`` and
    unit roundoff ``u``, each shaped as ``scores`` broadcasts it (so a call builds no views of them)."""

    version: int
    u: float
    twice_wb: torch.Tensor  # (J, hk): 2 W^T b of the last linear
    gram: torch.Tensor  # (J, hk, hk): W^T W, symmetric
    # laid out for ``_small_products``: the (J, out, in) weight as (in, J, out), then its ``in`` slices
    gram_spread: tuple[torch.Tensor, ...]
    middle_spread: list[tuple[torch.Tensor, ...]]  # per middle linear
    bias_sq: torch.Tensor  # (J,): ||b||^2
    # the bound as near + slope_x ||x|| + slope_h ||h|| per discriminator, in two rows: row 0 the
    # part linear in them, row 1 the square root r of the expansion's rounding a = r^2 (``scores``)
    near: torch.Tensor  # (2, 1, J)
    slope_x: torch.Tensor  # (2, 1, J)
    slope_h: torch.Tensor  # (2, 1, J)
    scale_root: float  # what the expansion's rounding in e, min(r, r^2 / e), adds to the bound
    scale_error: float  # and what the error itself adds
    h_to_error: torch.Tensor  # (J,) float64: ||W||_2 L, how far e moves per unit the first linear's does
    kernel: native.Prepared | None = None  # one row's scoring in one native call (clare.continual.native)


@dataclass
class StackedDiscriminators:
    """All discriminators of one layer (or of layers that read one input) in one storage.

    ``panel`` (D, J, S) holds per discriminator the first linear's weight (transposed, h1 columns),
    the last linear's weight (hk columns) and its bias (one column); ``first_bias`` (J, h1) and
    ``middle`` the rest. Every tensor here is a view of one flat storage.
    """

    panel: torch.Tensor
    first_bias: torch.Tensor
    middle: list[tuple[torch.Tensor, torch.Tensor]]  # (J, out, in) weight and (J, out) bias each
    error_mean: torch.Tensor  # (J,)
    error_std: torch.Tensor  # (J,)
    relu: list[bool]  # per linear, as every discriminator of the stack has it
    members: list[Discriminator]
    _cache: _Constants | None = field(default=None, repr=False)
    _input_means: torch.Tensor | None = field(default=None, repr=False)

    @classmethod
    @torch.no_grad()
    def adopt(cls, discriminators: Sequence[Discriminator]) -> StackedDiscriminators:
        """Copy the discriminators' weights into one new storage and make their parameters and
        statistics views of it (new Parameter objects, which share the storage's version counter)."""
        first = discriminators[0]
        linears = list(first.linears)
        if len(linears) < 2:
            raise ValueError("stacked scoring needs autoencoders with at least one hidden layer")
        if first.relu[-1]:
            raise ValueError("stacked scoring needs a linear output layer")
        count, width = len(discriminators), linears[0].in_features
        h1, hk = linears[0].out_features, linears[-1].in_features
        columns = h1 + hk + 1
        sizes = [width * count * columns, count * h1]
        sizes += [count * (lin.in_features + 1) * lin.out_features for lin in linears[1:-1]]
        sizes += [count, count]
        weight = first.linears[0].weight
        with torch.inference_mode(False):  # a stack first built while serving must stay trainable
            storage = torch.empty(sum(sizes), dtype=weight.dtype, device=weight.device)
        parts = list(storage.split(sizes))
        panel = parts[0].view(width, count, columns)
        first_bias = parts[1].view(count, h1)
        middle = []
        for part, lin in zip(parts[2:-2], linears[1:-1], strict=True):
            w, b = part.split([count * lin.in_features * lin.out_features, count * lin.out_features])
            middle.append((w.view(count, lin.out_features, lin.in_features), b.view(count, lin.out_features)))
        mean, std = parts[-2], parts[-1]
        for j, d in enumerate(discriminators):
            ls = d.linears
            panel[:, j, :h1].copy_(ls[0].weight.t())
            panel[:, j, h1 : h1 + hk].copy_(ls[-1].weight)
            panel[:, j, -1].copy_(ls[-1].bias)
            first_bias[j].copy_(ls[0].bias)
            for (w, b), lin in zip(middle, ls[1:-1], strict=True):
                w[j].copy_(lin.weight)
                b[j].copy_(lin.bias)
            mean[j].copy_(d.error_mean)
            std[j].copy_(d.error_std)
        for j, d in enumerate(discriminators):
            ls = d.linears
            views = [(panel[:, j, :h1].t(), first_bias[j])]
            views += [(w[j], b[j]) for w, b in middle]
            views.append((panel[:, j, h1 : h1 + hk], panel[:, j, -1]))
            for lin, (w, b) in zip(ls, views, strict=True):
                lin.weight = nn.Parameter(w, requires_grad=lin.weight.requires_grad)
                lin.bias = nn.Parameter(b, requires_grad=lin.bias.requires_grad)
            d.error_mean = mean[j]
            d.error_std = std[j]
        return cls(panel, first_bias, middle, mean, std, list(first.relu), list(discriminators))

    def __getstate__(self) -> dict:
        """A copy or a pickle leaves the derived constants behind: they hold the native kernel's
        addresses of this stack's tensors, which a copy must not read (it recomputes its own)."""
        state = dict(self.__dict__)
        state["_cache"] = None
        return state

    def slice(self, start: int, stop: int) -> StackedDiscriminators:
        """Discriminators start..stop-1, as views of the same storage."""
        return StackedDiscriminators(
            self.panel[:, start:stop],
            self.first_bias[start:stop],
            [(w[start:stop], b[start:stop]) for w, b in self.middle],
            self.error_mean[start:stop],
            self.error_std[start:stop],
            list(self.relu),
            self.members[start:stop],
        )

    def __len__(self) -> int:
        return self.panel.shape[1]

    # the per-linear view: (J, in, out) weights and (J, 1, out) biases -------------------------------
    @property
    def _widths(self) -> tuple[int, int]:
        hk = self.panel.shape[2] - 1 - self.first_bias.shape[1]
        return self.first_bias.shape[1], hk

    @property
    def weights(self) -> list[torch.Tensor]:
        h1, hk = self._widths
        first = self.panel[:, :, :h1].permute(1, 0, 2)
        last = self.panel[:, :, h1 : h1 + hk].permute(1, 2, 0)
        return [first, *(w.transpose(1, 2) for w, _ in self.middle), last]

    @property
    def biases(self) -> list[torch.Tensor]:
        last = self.panel[:, :, -1].t()
        return [b[:, None] for b in (self.first_bias, *(b for _, b in self.middle), last)]

    def errors(self, x: torch.Tensor) -> torch.Tensor:
        """Errors (J, B) of every discriminator on x (B, ..., D), layer by layer (no expansion)."""
        flat = x.reshape(-1, x.shape[-1])
        h = flat.expand(len(self), *flat.shape)  # (J, N, D), a view: no copy
        for weight, bias, relu in zip(self.weights, self.biases, self.relu, strict=True):
            h = torch.baddbmm(bias, h, weight.contiguous())  # a strided batch is far slower
            if relu:
                h = h.relu_()
        error = torch.linalg.vector_norm(h.sub_(flat), dim=-1)  # (J, N)
        return error.view(error.shape[0], x.shape[0], -1).mean(-1)

    # scoring by the expansion ---------------------------------------------------------------------
    @torch.no_grad()
    def _constants(self) -> _Constants:
        version = self.panel._version
        dtype = self.panel.dtype
        u = unit_roundoff(dtype, self.panel.device)
        if self._cache is not None and self._cache.version == version and self._cache.u == u:
            return self._cache
        h1, hk = self._widths
        width = self.panel.shape[0]
        with torch.inference_mode(False):
            last = self.panel[:, :, h1 : h1 + hk].permute(1, 0, 2).double()  # (J, D, hk)
            bias = self.panel[:, :, -1].t().double()  # (J, D)
            first = self.panel[:, :, :h1].permute(1, 0, 2).double()  # (J, D, h1)
            # ||h|| <= size_x ||x|| + size_1 for the exact activations and ||delta|| <= dx ||x|| + d1
            # for the rounding of either computation: forward error analysis with norms, where
            # ||W h|| <= ||W||_2 ||h|| and || |W| |h| || <= || |W| ||_2 ||h||
            size_x = spectral_norm(first)
            size_1 = torch.linalg.vector_norm(self.first_bias.double(), dim=1)
            g = gamma(width + 1, u)
            dx, d1 = g * spectral_norm(first.abs()), g * size_1
            lipschitz = torch.ones_like(size_x)  # of the middle layers, h1 -> hk (relu is 1-Lipschitz)
            for w, b in self.middle:
                w = w.double()
                spectral = spectral_norm(w)
                magnitude = spectral_norm(w.abs())
                nb = torch.linalg.vector_norm(b.double(), dim=1)
                g = gamma(w.shape[2] + 1, u)
                dx, d1 = (
                    spectral * dx + g * magnitude * (size_x + dx),
                    spectral * d1 + g * (magnitude * (size_1 + d1) + nb),
                )
                size_x, size_1 = spectral * size_x, spectral * size_1 + nb
                lipschitz = lipschitz * spectral
            last_spectral = spectral_norm(last)
            bias_sq = bias.square().sum(1)
            bias_norm = bias_sq.sqrt()
            last_norm = torch.linalg.vector_norm(last, dim=(1, 2))  # ||W||_F
            # ||W||_2 ||delta|| <= delta_x ||x|| + delta_1
            delta_x, delta_1 = last_spectral * dx, last_spectral * d1
            # the bound of ``scores``: SAFETY ((1 + g_e) (root + 2 fdelta + g_l (fh + 2 fdelta + ||b||))
            # + g_e e), with fh = ||W||_F ||h||, fdelta = delta_x ||x|| + delta_1, root the expansion's
            # rounding in e, g_l the last linear's and g_e the residual's and norm's, multiplied out
            g_last, g_error = gamma(hk + 1, u), gamma(width + 2, u) + u
            outer = SAFETY * (1 + g_error)
            per_fdelta = 2 * outer * (1 + g_last)
            # the expansion's rounding in e^2 is r^2, r = root_scale (fh + ||b|| + ||x||)
            root_scale = math.sqrt(2 * gamma(width + 2 * hk + 10, u))
            near = [per_fdelta * delta_1 + outer * g_last * bias_norm, root_scale * bias_norm]
            slope_x = [per_fdelta * delta_x, torch.full_like(delta_x, root_scale)]
            slope_h = [outer * g_last * last_norm, root_scale * last_norm]
            gram = torch.bmm(last.transpose(1, 2), last)
            k = _Constants(
                version=version,
                u=u,
                twice_wb=(2 * torch.einsum("jdk,jd->jk", last, bias)).to(dtype).contiguous(),
                gram=gram.to(dtype).contiguous(),
                gram_spread=_spread(gram.to(dtype)),
                middle_spread=[_spread(w) for w, _ in self.middle],
                bias_sq=bias_sq.to(dtype),
                near=torch.stack(near)[:, None].to(dtype),
                slope_x=torch.stack(slope_x)[:, None].to(dtype),
                slope_h=torch.stack(slope_h)[:, None].to(dtype),
                scale_root=outer,
                scale_error=SAFETY * g_error,
                h_to_error=last_spectral * lipschitz,
            )
            k.kernel = self._kernel(k)
            self._cache = k
        return self._cache

    def _kernel(self, k: _Constants) -> native.Prepared | None:
        """The native kernel prepared for this stack, where it is built and the tensors are float32 on
        the CPU (what it reads); None otherwise, and torch scores."""
        if self.panel.dtype != torch.float32 or self.panel.device.type != "cpu":
            return None
        library = native.kernel()
        if library is None:
            return None
        middle = [(w.contiguous(), b.contiguous()) for w, b in self.middle]
        return native.prepare(
            library, self.panel.contiguous(), self.first_bias.contiguous(), middle, self.relu, k.gram,
            k.twice_wb, k.bias_sq.contiguous(), k.near.contiguous(), k.slope_x.contiguous(),
            k.slope_h.contiguous(), k.scale_root, k.scale_error, self._screen(library, k),
        )  # fmt: skip

    def _screen(self, library: ctypes.CDLL, k: _Constants) -> native.Screen | None:
        """The float16 screen (``native.Screen``) where the build has one, the panel is large enough to
        gain from it (``native.SCREEN_MIN_BYTES``) and finite in float16, and the layer's input varies;
        None otherwise.

        Its bound: the float16 panel is the panel minus a residual R, known exactly. Then x @ panel moves
        by x @ R, so the first linear's output by at most ||R_1||_2 ||x|| (R_1 its part of R), h by L times
        that (L the middle layers' Lipschitz constant, relu's is 1) and e, Lipschitz in h with ||W||_2,
        by ||W||_2 L ||R_1||_2 ||x||. Through the last linear and its bias, W^T x and x.b move e^2 by at
        most a = 2 ||x|| (||R_W||_2 ||h|| + ||r_b||), so e by min(sqrt(a), a / e). The float32 bound on
        the screen's own weights, whose norms lie within (1 + u16) of the panel's, and those changes
        together are widened by 4 u16 for the rounding of h and e that the changes are read with."""
        too_small = self.panel.numel() * self.panel.element_size() < native.SCREEN_MIN_BYTES
        # a layer whose input never varied within a stage (the text projection) sees one input an
        # episode, which the kernel's prefix cache holds whole after the first call: nothing to screen
        if too_small or self.near_constant() or not native.screen_supported(library):
            return None
        half = self.panel.to(torch.float16).contiguous()
        if not bool(torch.isfinite(half).all()):
            return None
        h1, hk = self._widths
        with torch.inference_mode(False):
            # exact in float32: a weight and its float16 rounding lie within a factor of two (Sterbenz)
            residual = (self.panel - half.float()).permute(1, 0, 2)  # (J, D, S)
            first = k.h_to_error * spectral_norm(residual[:, :, :h1].double())
            per_h = 2 * spectral_norm(residual[:, :, h1 : h1 + hk].double())
            per_1 = 2 * torch.linalg.vector_norm(residual[:, :, -1].double(), dim=1)
        dtype = self.panel.dtype
        scale = 1 + 4 * torch.finfo(torch.float16).eps / 2
        return native.Screen(half, first.to(dtype), per_h.to(dtype), per_1.to(dtype), scale)

    @staticmethod
    def _one_row(x: torch.Tensor) -> torch.Tensor | None:
        """x as the kernel's single row (1, D), where x is one float32 CPU row (no token axes); None
        where torch scores it."""
        if x.dim() != 2 or x.shape[0] != 1 or x.dtype != torch.float32 or x.device.type != "cpu":
            return None
        return x.contiguous()

    @torch.no_grad()
    def scores(self, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Errors (J, B) of every discriminator on x (B, ..., D) by the expansion, and bounds (J, B) on
        how far each lies from what the discriminator computes alone (the module docstring).

        Every step keeps the rows' axis first, (N, J, ...), as the panel product gives it, so no step
        transposes its output; the bound is a few fused multiply-adds with the constants of
        ``_constants``, which fold its per-discriminator factors together. At batch 1 the call's cost
        is the panel product (memory-bound) and a fixed cost per torch call, about 40 of them."""
        k = self._constants()
        if k.kernel is not None and (row := self._one_row(x)) is not None:
            scored = k.kernel(row, native.segment_ends([len(self)]))
            return scored.errors, scored.bounds
        width, count, columns = self.panel.shape
        h1, hk = self._widths
        flat = x.reshape(-1, width)
        rows = flat.shape[0]
        out = (flat @ self.panel.flatten(1)).view(rows, count, columns)
        h = out[..., :h1] + self.first_bias  # (N, J, h1)
        if self.relu[0]:
            h = h.relu_()
        for (w, b), spread, relu in zip(self.middle, k.middle_spread, self.relu[1:-1], strict=True):
            h = _small_products(w, spread, h, b)
            if relu:
                h = h.relu_()
        # G h + 2 W^T b - 2 W^T x, then e^2 = ||x||^2 - 2 x.b + ||b||^2 + h . (that)
        v = _small_products(k.gram, k.gram_spread, h)
        v.add_(torch.add(k.twice_wb, out[..., h1 : h1 + hk], alpha=-2.0))
        xx = torch.linalg.vecdot(flat, flat)  # (N,)
        square = torch.add(k.bias_sq, out[..., -1], alpha=-2.0)  # (N, J)
        square.add_(torch.linalg.vecdot(h, v)).add_(xx[:, None])
        error = square.clamp_min_(0.0).sqrt_()
        # row 0: the bound's part linear in ||x|| and ||h||; row 1: r, the expansion's rounding in e^2
        # is a = r^2, in e min(sqrt(a), a / e) = r^2 / max(r, e)
        parts = torch.addcmul(k.near, k.slope_x, xx.sqrt()[:, None])
        parts.addcmul_(k.slope_h, torch.linalg.vector_norm(h, dim=-1))
        bound, r = parts[0], parts[1]
        root = r.square().div_(torch.maximum(r, error).clamp_min_(torch.finfo(error.dtype).tiny))
        bound.add_(root, alpha=k.scale_root).add_(error, alpha=k.scale_error)
        if x.dim() > 2:  # token axes: the error is the mean over tokens
            tokens = rows // x.shape[0]
            error = error.reshape(x.shape[0], tokens, count).mean(1)
            bound = bound.reshape(x.shape[0], tokens, count).mean(1)
            bound.add_(error, alpha=SAFETY * gamma(tokens, k.u))
        return error.t(), bound.t()

    @torch.no_grad()
    def certify(self, errors: torch.Tensor, bounds: torch.Tensor, x: torch.Tensor) -> torch.Tensor:
        """``errors`` (J, B) whose argmin over J is exactly the per-discriminator one: where ``bounds``
        leave more than one candidate for a sample, the candidates compute their errors alone."""
        return _certify(errors, bounds, x, self.members)

    @torch.no_grad()
    def certified(self, x: torch.Tensor, counts: Sequence[int]) -> list[torch.Tensor]:
        """Per consecutive segment of ``counts`` discriminators (one layer's each, where the stack scores
        several layers' together), errors (n, B) on x whose argmin is the per-discriminator argmin
        (``scores``, ``certify``). At one row the native kernel also counts each segment's candidates,
        and a segment with one is certain without a further call."""
        kernel = self._constants().kernel
        candidates: list[int] | None = None
        if kernel is not None and (row := self._one_row(x)) is not None:
            errors, bounds, candidates, _ = kernel(row, native.segment_ends(list(counts)))
        else:
            errors, bounds = self.scores(x)
        parts, start = [], 0
        for segment, n in enumerate(counts):
            part = errors[start : start + n]
            if candidates is None or candidates[segment] != 1:
                part = _certify(part, bounds[start : start + n], x, self.members[start : start + n])
            parts.append(part)
            start += n
        return parts

    def routing_errors(self, x: torch.Tensor) -> torch.Tensor:
        """Errors (J, B) on x whose argmin is the per-discriminator argmin (``scores``, ``certify``)."""
        return self.certified(x, [len(self)])[0]

    # statistics -----------------------------------------------------------------------------------
    def input_means(self) -> torch.Tensor:
        """(J, D): each discriminator's ``input_mean``, NaN rows where its stage recorded none; gathered
        once, since a member's mean is set when its stage trains, before the stack is built."""
        if self._input_means is None:
            means = torch.stack([d.input_mean for d in self.members])
            recorded = torch.stack([d.input_count for d in self.members]) > 0
            self._input_means = means.masked_fill(~recorded[:, None], float("nan"))
        return self._input_means

    def near_constant(self) -> bool:
        """Every discriminator of the layer saw a (nearly) constant input on its own stage."""
        return bool(near_constant(self.error_mean, self.error_std).all())

    def scale(self, ratio: float) -> torch.Tensor:
        """The effective standard deviation (J,) of every discriminator (see ``effective_std``)."""
        return effective_std(self.error_mean, self.error_std, ratio)

    def z_scores(self, errors: torch.Tensor, ratio: float, absolute: bool) -> torch.Tensor:
        """Per-sample ``(e - mu) / sigma_eff`` (J, B), or its absolute value; Eq. 6 is its mean."""
        z = (errors - self.error_mean[:, None]) / self.scale(ratio)[:, None]
        return z.abs() if absolute else z


def _certify(
    errors: torch.Tensor, bounds: torch.Tensor, x: torch.Tensor, members: Sequence[Discriminator]
) -> torch.Tensor:
    """``StackedDiscriminators.certify`` for the discriminators ``members``, whose errors are ``errors``."""
    if errors.shape[0] == 1:
        return errors
    ceiling = (errors + bounds).amin(0)
    candidates = (errors - bounds) <= ceiling
    count = candidates.sum(0)
    uncertain = count != 1
    if not bool(uncertain.any()):
        return errors
    if bool((count == 0).any()):  # not finite: every discriminator computes alone
        recompute = list(range(errors.shape[0]))
    else:
        recompute = candidates[:, uncertain].any(1).nonzero().squeeze(1).tolist()
    errors = errors.clone()
    for j in recompute:
        errors[j] = members[j].error(x)
    return errors
