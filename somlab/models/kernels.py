"""Hand-differentiated hot loops, run as ``torch.compile`` kernels (eager where compiling is off).

SOM's goal inference runs, after every observed action, ``num_steps`` iterations of a forward
and a backward pass through the policy network with respect to the estimate alone (paper
§3, Algorithm 1 lines 13–18; :func:`somlab.models.inference.infer_other_goal`). Here one
such iteration is written out by hand, forward and gradient, as one pure function of
tensors: :func:`inference_iteration`. It computes the same quantity as
``autograd.grad(cross_entropy(f(s, gumbel_softmax(z̃), z_self), a).sum(), z̃)`` and takes the
same SGD step; the tests check it against that autograd formulation (float64, 1e-10). The
learner's unroll has the same treatment for its LSTM cell (:func:`lstm_cell_forward`,
:func:`lstm_cell_backward`; backpropagation through time in
:class:`somlab.models.pool._Recurrence`).

Why by hand: autograd builds and walks a graph of ~60 small nodes each iteration, and the
transcendental functions dominate what is left. Written out, the iteration is a chain of
elementwise expressions between a few small batched matrix products, which inductor
(``torch.compile``) fuses into a handful of loops. Two expressions are rewritten into
identities that compile to cheaper code, with the same values up to float rounding
(~1e-7 in float32, ~1e-16 in float64):

- ``tanh(x) = 2·σ(2x) − 1`` (the LSTM's cell input and output);
- ``elu(x) = max(x, 0) + (exp(min(x, 0)) − 1)``, whose derivative is ``exp(min(x, 0))``.

:func:`compiled` wraps a kernel in ``torch.compile(dynamic=True)`` (one compilation for all
batch sizes), and falls back to the eager function, with one warning, where compiling fails
(no C++ compiler; no Triton on a GPU). ``train.compile`` ("auto", "on", "off") chooses.
"""

from __future__ import annotations

import warnings
from collections.abc import Callable

import torch


def tanh(x: torch.Tensor) -> torch.Tensor:
    """``tanh(x)`` as ``2σ(2x) − 1`` (the same value; compiles to an exp-based loop)."""
    return 2 * torch.sigmoid(2 * x) - 1


def elu_and_slope(x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """``elu(x)`` (α = 1) and its derivative ``exp(min(x, 0))``; exact for ``x > 0``."""
    slope = torch.exp(x.clamp_max(0))
    return x.clamp_min(0) + (slope - 1), slope


def inference_iteration(
    z: torch.Tensor,
    uniform: torch.Tensor,
    fixed: torch.Tensor,
    c: torch.Tensor,
    w_goal: torch.Tensor,
    w_fc1: torch.Tensor,
    b_fc1: torch.Tensor,
    w_fc2: torch.Tensor,
    b_fc2: torch.Tensor,
    w_policy: torch.Tensor,
    b_policy: torch.Tensor,
    target: torch.Tensor,
    weight: torch.Tensor,
    lr: torch.Tensor,
    inv_temperature: torch.Tensor,
) -> torch.Tensor:
    """One SGD iteration on the estimate logits ``z`` ``[P, M, K]``, gradient by hand.

    Forward (P agents' stacked weights, ``[P, in, out]``; biases ``[P, 1, out]``):

        g      = softmax((z + gumbel(uniform)) / τ)                 [P, M, K]
        gates  = fixed + g @ w_goal                                  [P, M, 4H]  (i, f, g, o)
        c'     = σ(f)·c + σ(i)·tanh(g);  h = σ(o)·tanh(c')           [P, M, H]
        x      = elu(elu(h @ w_fc1 + b_fc1) @ w_fc2 + b_fc2)
        logits = x @ w_policy + b_policy                             [P, M, A]
        loss   = Σ weight · cross_entropy(logits, target)

    ``fixed`` holds the parts of the gates that do not change between iterations
    (observation, own goal, saved recurrent state, biases); ``c`` is the saved cell state.
    ``target`` ``[P, M, A]`` is the one-hot of the observed action, ``weight`` ``[P, M]``
    the live mask (0 for padding and finished episodes: no gradient). ``uniform`` is the
    iteration's ``U(0, 1)`` draw; ``lr`` and ``inv_temperature`` are 0-dim tensors (not
    Python floats, so that a compiled kernel serves every value). Returns
    ``z − lr · ∂loss/∂z``.
    """
    gumbel = -torch.log((-torch.log(uniform.clamp_min(1e-10))).clamp_min(1e-10))
    g = torch.softmax((z + gumbel) * inv_temperature, dim=-1)
    h, _, saved = lstm_cell_forward(torch.baddbmm(fixed, g, w_goal), c)
    x1, slope1 = elu_and_slope(torch.baddbmm(b_fc1, h, w_fc1))
    x2, slope2 = elu_and_slope(torch.baddbmm(b_fc2, x1, w_fc2))
    # the narrow policy product with its weight out-major: MKL's faster layout (pool._Heads)
    w_policy_t = w_policy.transpose(1, 2).contiguous()
    logits = torch.baddbmm(b_policy, x2, w_policy_t.transpose(1, 2))
    # Backward: ∂loss/∂logits = weight · (softmax − onehot), then down the same path.
    d_logits = (torch.softmax(logits, dim=-1) - target) * weight[..., None]
    d_a2 = torch.bmm(d_logits, w_policy_t) * slope2
    d_a1 = torch.bmm(d_a2, w_fc2.transpose(1, 2)) * slope1
    d_h = torch.bmm(d_a1, w_fc1.transpose(1, 2))
    d_gates, _ = lstm_cell_backward(d_h, None, saved, c)  # c' feeds nothing further
    # ∂/∂g = d_gates @ w_goalᵀ, one row reduction per goal fused into the kernel: K is a
    # handful (3 goals), and the extern product for 3 outputs costs more (7.7 against 8.0 ms
    # per call of 5 iterations, Coin)
    d_g = torch.cat(
        [(d_gates * w_goal[:, k : k + 1]).sum(-1, keepdim=True) for k in range(w_goal.shape[1])],
        -1,
    )
    d_z = g * (d_g - (g * d_g).sum(-1, keepdim=True)) * inv_temperature
    return z - lr * d_z


ITERATIONS_PER_CALL = 5
"""How many inference iterations one kernel call runs (:func:`inference_iterations`): each
call has a fixed cost, so fewer, longer calls are cheaper per step, while a longer kernel
takes longer to compile; 5 is the compromise measured in docs/PERFORMANCE.md. A remainder
(``num_steps`` not a multiple of 5) is one more, shorter kernel."""


def inference_iterations(z: torch.Tensor, uniforms: torch.Tensor, *rest: torch.Tensor):
    """:func:`inference_iteration` once per ``uniforms[s]`` (``[S, P, M, K]``), in order: the
    arguments after ``uniform`` are the same for every iteration."""
    for uniform in uniforms.unbind(0):
        z = inference_iteration(z, uniform, *rest)
    return z


def lstm_cell_forward(
    gates: torch.Tensor, c: torch.Tensor
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """One LSTM step from the summed gate pre-activations ``[..., 4H]`` (i, f, g, o) and the
    cell state ``[..., H]``: the new ``h``, the new ``c`` and the activations the backward
    pass needs, ``[..., 5H]`` = (σ(i), σ(f), tanh(g), σ(o), tanh(c'))."""
    i, f, g, o = gates.chunk(4, dim=-1)
    s_i, s_f, t_g, s_o = torch.sigmoid(i), torch.sigmoid(f), tanh(g), torch.sigmoid(o)
    c_new = s_f * c + s_i * t_g
    t_c = tanh(c_new)
    return s_o * t_c, c_new, torch.cat([s_i, s_f, t_g, s_o, t_c], dim=-1)


def lstm_cell_backward(
    d_h: torch.Tensor, d_c_next: torch.Tensor | None, saved: torch.Tensor, c: torch.Tensor
) -> tuple[torch.Tensor, torch.Tensor]:
    """The gradient of one :func:`lstm_cell_forward` step: from ``∂/∂h'`` and the ``∂/∂c'``
    coming back from the next step (None: none), the activations ``saved`` and the previous
    cell state ``c``, returns ``∂/∂gates`` ``[..., 4H]`` and ``∂/∂c`` ``[..., H]``."""
    s_i, s_f, t_g, s_o, t_c = saved.chunk(5, dim=-1)
    d_c = d_h * s_o * (1 - t_c * t_c)
    if d_c_next is not None:
        d_c = d_c_next + d_c
    d_gates = torch.cat(
        [
            d_c * t_g * s_i * (1 - s_i),
            d_c * c * s_f * (1 - s_f),
            d_c * s_i * (1 - t_g * t_g),
            d_h * t_c * s_o * (1 - s_o),
        ],
        dim=-1,
    )
    return d_gates, d_c * s_f


def pin_vector_width() -> None:
    """Make inductor's choice of CPU vector width part of its disk-cache key, once per process.

    Inductor picks the widest vector ISA that the CPU lists and that passes a probe (compile
    a test program, ``dlopen`` it in a child Python within 60 s). On a loaded machine the
    probe can time out, and that process generates 8-lane AVX2 code on an AVX-512 machine.
    The FX-graph cache key does not hold that choice, so a later process loads the 8-lane
    source under the same key and rebuilds it with AVX-512 flags: heap corruption, exit 134
    (measured: docs/PERFORMANCE.md, "a bad entry in torch's compile cache"). With
    ``cpp.simdlen`` set to the width this process picked, the width is in the key: an entry
    built at another width is a cache miss, never a wrong kernel. A width set by the user
    (``torch._inductor.config.cpp.simdlen``) is kept.
    """
    from torch._inductor import config as inductor_config
    from torch._inductor import cpu_vec_isa

    if inductor_config.cpp.simdlen is None:
        inductor_config.cpp.simdlen = cpu_vec_isa.pick_vec_isa().bit_width()


class _Compiled:
    """``torch.compile(fn, dynamic=True)``; on a failure to compile, one warning and ``fn``."""

    def __init__(self, fn: Callable) -> None:
        self.fn = fn
        pin_vector_width()
        self.kernel = torch.compile(fn, dynamic=True)
        self.failed = False

    def __call__(self, *args: torch.Tensor) -> torch.Tensor:
        if not self.failed:
            try:
                return self.kernel(*args)
            except Exception as error:  # noqa: BLE001 (no compiler, no Triton, ...: fall back)
                self.failed = True
                first_line = str(error).splitlines()[0] if str(error) else ""
                warnings.warn(
                    f"torch.compile failed for {self.fn.__name__} ({type(error).__name__}: "
                    f"{first_line}); running it eagerly (train.compile=off skips compiling)",
                    RuntimeWarning,
                    stacklevel=2,
                )
        return self.fn(*args)


_COMPILED: dict[Callable, _Compiled] = {}


def compiled(fn: Callable) -> Callable:
    """``fn`` as a ``torch.compile`` kernel, built once per process (see :class:`_Compiled`)."""
    if fn not in _COMPILED:
        _COMPILED[fn] = _Compiled(fn)
    return _COMPILED[fn]
