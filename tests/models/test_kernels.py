"""The hand-differentiated kernels (somlab.models.kernels) against autograd, eager and compiled.

Each kernel's forward is checked against the network's own layers (``torch.tanh``,
``F.elu``, ``lstm_update``) and its gradient against ``torch.autograd`` through them, in
float64 at 1e-10; the compiled kernels against the eager ones in float32; and the recurrence
(``pool._Recurrence``) against autograd through the per-step cell, for the input gates and
both recurrent parameters.
"""

from __future__ import annotations

import os
import subprocess
import sys
import warnings

import pytest
import torch
import torch.nn.functional as F

from somlab.models import kernels, pool
from somlab.models.network import lstm_update
from tests.models import single_thread  # noqa: F401 (autouse fixture)

P, M, K, H, A = 3, 7, 4, 5, 6


def gen(seed: int) -> torch.Generator:
    return torch.Generator().manual_seed(seed)


def randn(*shape, seed: int, scale: float = 1.0, dtype=torch.float64) -> torch.Tensor:
    return (scale * torch.randn(shape, generator=gen(seed))).to(dtype)


def test_tanh_and_elu_identities():
    x = torch.linspace(-30, 30, 20001, dtype=torch.float64)
    assert torch.allclose(kernels.tanh(x), torch.tanh(x), rtol=0, atol=1e-15)
    elu, slope = kernels.elu_and_slope(x)
    assert torch.allclose(elu, F.elu(x), rtol=0, atol=1e-15)
    pos = x > 0
    assert torch.equal(elu[pos], x[pos])  # exact on the positive side
    xx = x.clone().requires_grad_(True)
    (d,) = torch.autograd.grad(F.elu(xx).sum(), xx)
    assert torch.allclose(slope, d, rtol=0, atol=1e-15)
    x32 = x.float()
    assert (kernels.tanh(x32) - torch.tanh(x32)).abs().max() < 3e-7
    assert (kernels.elu_and_slope(x32)[0] - F.elu(x32)).abs().max() < 3e-7


def iteration_problem(dtype=torch.float64, seed: int = 0):
    """Inputs of ``inference_iteration``: padding/frozen rows (weight 0) included."""
    actions = torch.randint(A, (P, M), generator=gen(seed))
    weight = (torch.rand(P, M, generator=gen(seed + 1)) > 0.3).to(dtype)
    return dict(
        z=randn(P, M, K, seed=seed + 2, dtype=dtype),
        uniform=torch.rand(P, M, K, generator=gen(seed + 3)),
        fixed=randn(P, M, 4 * H, seed=seed + 4, dtype=dtype),
        c=randn(P, M, H, seed=seed + 5, dtype=dtype),
        w_goal=randn(P, K, 4 * H, seed=seed + 6, scale=1.5, dtype=dtype),
        w_fc1=randn(P, H, H, seed=seed + 7, dtype=dtype),
        b_fc1=randn(P, 1, H, seed=seed + 8, scale=0.3, dtype=dtype),
        w_fc2=randn(P, H, H, seed=seed + 9, dtype=dtype),
        b_fc2=randn(P, 1, H, seed=seed + 10, scale=0.3, dtype=dtype),
        w_policy=randn(P, H, A, seed=seed + 11, scale=2.0, dtype=dtype),
        b_policy=randn(P, 1, A, seed=seed + 12, scale=0.3, dtype=dtype),
        target=F.one_hot(actions, A).to(dtype),
        weight=weight,
        lr=torch.tensor(0.3, dtype=dtype),
        inv_temperature=torch.tensor(1 / 0.7, dtype=dtype),
    )


def autograd_iteration(a: dict) -> torch.Tensor:
    """The same iteration through the network's own layers, gradient by autograd."""
    z = a["z"].clone().requires_grad_(True)
    gumbel = -torch.log(-torch.log(a["uniform"]))
    g = F.softmax((z + gumbel) * a["inv_temperature"], dim=-1)
    h = lstm_update(a["fixed"] + torch.bmm(g, a["w_goal"]), a["c"]).h
    x = F.elu(torch.baddbmm(a["b_fc1"], h, a["w_fc1"]))
    x = F.elu(torch.baddbmm(a["b_fc2"], x, a["w_fc2"]))
    logits = torch.baddbmm(a["b_policy"], x, a["w_policy"])
    ce = F.cross_entropy(
        logits.reshape(-1, A), a["target"].argmax(-1).reshape(-1), reduction="none"
    )
    (grad,) = torch.autograd.grad((ce.view(P, M) * a["weight"]).sum(), z)
    return (a["z"] - a["lr"] * grad).detach()


def test_inference_iteration_equals_autograd():
    a = iteration_problem()
    expected = autograd_iteration(a)
    got = kernels.inference_iteration(**a)
    assert (got - a["z"]).abs().max() > 1e-2  # a real step
    assert torch.allclose(got, expected, rtol=0, atol=1e-10)
    frozen = a["weight"] == 0
    assert torch.equal(got[frozen], a["z"][frozen])  # no loss, no step


def test_inference_iterations_run_one_iteration_per_uniform_in_order():
    a = iteration_problem(seed=5)
    uniforms = torch.rand(7, P, M, K, generator=gen(6))
    z = a["z"]
    rest = list(a.values())[2:]
    for u in uniforms:
        z = kernels.inference_iteration(z, u, *rest)
    got = kernels.inference_iterations(a["z"], uniforms, *rest)
    assert torch.equal(got, z)
    assert not torch.equal(got, kernels.inference_iterations(a["z"], uniforms.flip(0), *rest))


def test_lstm_cell_forward_and_backward_equal_autograd():
    gates = randn(P, M, 4 * H, seed=20).requires_grad_(True)
    c = randn(P, M, H, seed=21).requires_grad_(True)
    d_h, d_c_next = randn(P, M, H, seed=22), randn(P, M, H, seed=23)
    ref = lstm_update(gates, c)
    h, c_new, saved = kernels.lstm_cell_forward(gates.detach(), c.detach())
    assert torch.allclose(h, ref.h, rtol=0, atol=1e-12)
    assert torch.allclose(c_new, ref.c, rtol=0, atol=1e-12)
    d_gates_ref, d_c_ref = torch.autograd.grad(
        (ref.h * d_h).sum() + (ref.c * d_c_next).sum(), (gates, c)
    )
    d_gates, d_c = kernels.lstm_cell_backward(d_h, d_c_next, saved, c.detach())
    assert torch.allclose(d_gates, d_gates_ref, rtol=0, atol=1e-12)
    assert torch.allclose(d_c, d_c_ref, rtol=0, atol=1e-12)


@pytest.mark.parametrize("compiled", [False, True])
def test_recurrence_equals_autograd_through_the_cell(compiled: bool):
    """Hidden states and the gradients of the input gates and w_hh (BPTT by hand) against
    autograd through ``lstm_update`` step by step (the biases are in the input gates)."""
    T = 4
    dtype = torch.float32 if compiled else torch.float64
    tol = 1e-5 if compiled else 1e-10
    gates_in = randn(P, T, M, 4 * H, seed=30, dtype=dtype).requires_grad_(True)
    w_hh = randn(P, H, 4 * H, seed=31, scale=0.7, dtype=dtype).requires_grad_(True)
    d_out = randn(P, T, M, H, seed=33, dtype=dtype)

    h = c = torch.zeros(P, M, H, dtype=dtype)
    hs = []
    for t in range(T):
        h, c = lstm_update(gates_in[:, t] + torch.bmm(h, w_hh), c)
        hs.append(h)
    ref = torch.stack(hs, 1)
    ref_grads = torch.autograd.grad((ref * d_out).sum(), (gates_in, w_hh))

    got = pool._Recurrence.apply(gates_in, w_hh, compiled)
    grads = torch.autograd.grad((got * d_out).sum(), (gates_in, w_hh))
    assert torch.allclose(got, ref, rtol=0, atol=tol)
    for g, r in zip(grads, ref_grads, strict=True):
        assert r.abs().max() > 1e-2
        assert torch.allclose(g, r, rtol=0, atol=tol)


def test_compiled_inference_iteration_equals_eager():
    a = iteration_problem(torch.float32, seed=3)
    eager = kernels.inference_iteration(**a)
    got = kernels.compiled(kernels.inference_iteration)(*a.values())
    assert torch.allclose(got, eager, rtol=1e-5, atol=1e-5)
    # every batch size through the one kernel (dynamic shapes), a frozen row included
    rows = ("z", "uniform", "fixed", "c", "target", "weight")
    b = {k: (v[:, :3] if k in rows else v) for k, v in a.items()}
    got = kernels.compiled(kernels.inference_iteration)(*b.values())
    assert torch.allclose(got, kernels.inference_iteration(**b), rtol=1e-5, atol=1e-5)


def doubled(x: torch.Tensor) -> torch.Tensor:
    return 2 * x + 1


def test_a_kernel_that_cannot_be_compiled_runs_eagerly_with_a_warning():
    """No usable C++ compiler: one warning, then the eager function (the same result)."""
    import torch._inductor.config as inductor_config

    kernels._COMPILED.pop(doubled, None)
    x = torch.arange(5.0)
    no_compiler = {
        "cpp.cxx": ("/nonexistent/c++",),
        "fx_graph_cache": False,
        "cpp.simdlen": inductor_config.cpp.simdlen,  # restored: the pin sees no compiler here
    }
    with inductor_config.patch(no_compiler):
        with pytest.warns(RuntimeWarning, match="torch.compile failed for doubled"):
            assert torch.equal(kernels.compiled(doubled)(x), doubled(x))
        with warnings.catch_warnings():
            warnings.simplefilter("error")  # no second warning
            assert torch.equal(kernels.compiled(doubled)(x + 1), doubled(x + 1))
    kernels._COMPILED.pop(doubled, None)


_CHILD = """
import torch
from torch._inductor import config
from somlab.models import kernels
torch.set_num_threads(1)
gates, c = torch.randn(6, 4 * 37, generator=torch.Generator().manual_seed(0)), torch.zeros(6, 37)
got = kernels.compiled(kernels.lstm_cell_forward)(gates, c)
want = kernels.lstm_cell_forward(gates, c)
assert all(torch.allclose(g, w, atol=1e-5) for g, w in zip(got, want))
print(config.cpp.simdlen)
"""


def test_a_kernel_cached_at_another_vector_width_is_compiled_again(tmp_path):
    """Inductor's disk cache keyed without the vector width let an 8-lane (AVX2) kernel,
    written by a process whose ISA probe had timed out, be rebuilt with AVX-512 flags by the
    next process: heap corruption (docs/PERFORMANCE.md). kernels.pin_vector_width puts the
    width in the key. Here the first process is made to pick AVX2 (ATEN_CPU_CAPABILITY), the
    second picks the machine's widest; they share one cache, and the second must compile its
    own entry rather than load the first's."""
    from torch._inductor import cpu_vec_isa

    if cpu_vec_isa.pick_vec_isa().bit_width() <= 256 or "avx2" not in map(
        str, cpu_vec_isa.valid_vec_isa_list()
    ):
        pytest.skip("needs a CPU whose widest vector ISA is wider than AVX2")
    env = {**os.environ, "TORCHINDUCTOR_CACHE_DIR": str(tmp_path / "inductor")}
    widths = []
    for capability in ("avx2", None):
        child_env = dict(env)
        child_env.pop("ATEN_CPU_CAPABILITY", None)
        if capability:
            child_env["ATEN_CPU_CAPABILITY"] = capability
        done = subprocess.run(
            [sys.executable, "-c", _CHILD], env=child_env, capture_output=True, text=True
        )
        assert done.returncode == 0, done.stderr[-2000:]
        widths.append(done.stdout.split()[-1])
    entries = sorted(p.parent.name for p in (tmp_path / "inductor" / "fxgraph").glob("*/*/*"))
    assert len(entries) == 2 and entries[0] != entries[1]  # one entry per width, two keys
    assert widths == ["256", str(cpu_vec_isa.pick_vec_isa().bit_width())]
