"""articu::context_plan: a plan built once gives every context op bitwise the results and
gradients of building it per call, a plan of other rows or sizes is refused naming 'plan',
and on CUDA a step with a prebuilt plan never synchronises with the host."""
import pytest
import torch

import articu_ops
from photometric_cases import ring_scene, with_grad
from test_geometric_consistency import DIFF, consistency_scene

KINDS = ["photometric", "depth", "normal"]


def scene(kind, device, **opts):
    if kind == "photometric":
        args = with_grad(ring_scene(n_cams=4, H=10, W=14, **opts), device=device)
        n_targets, n_sources, automask = args["target_images"].shape[0], args["source_images"].shape[0], True
    else:
        args = consistency_scene(kind, device=device, **opts)
        field = "source_depth" if kind == "depth" else "source_normals"
        n_targets, n_sources, automask = args["target_depth"].shape[0], args[field].shape[0], False
    plan = articu_ops.context_plan(args["contexts"], args["mvrc"], args["groups"], n_targets, n_sources,
                                   allow_automask=automask)
    return args, plan


def op(kind):
    return articu_ops.photometric_loss if kind == "photometric" else getattr(articu_ops, f"{kind}_consistency")


def leaves(kind):
    return ("target_depth", "src_T_tgt") if kind == "photometric" else DIFF[kind]


def outputs_and_grads(kind, args, weights):
    out = op(kind)(**args)
    return out, torch.autograd.grad((out[0] * weights).sum(), [args[k] for k in leaves(kind)])


@pytest.mark.parametrize("kind", KINDS)
@pytest.mark.parametrize("mvrc", [False, True])
def test_a_prebuilt_plan_gives_bitwise_the_same_results_and_gradients(device, kind, mvrc):
    args, plan = scene(kind, device, mvrc=mvrc)
    if kind != "photometric":   # bitwise needs the fixed-point scatter: float atomics add in any order on CUDA
        args["deterministic"] = True
    assert plan.dtype == torch.int32 and plan.dim() == 1 and plan.device == args["contexts"].device
    w = torch.randn(args["groups"].shape[0], 1, 10, 14, dtype=torch.float64, device=device)
    want, want_grads = outputs_and_grads(kind, args, w)
    got, got_grads = outputs_and_grads(kind, {**args, "plan": plan}, w)
    assert want[1].any()
    for a, b in zip((*got, *got_grads), (*want, *want_grads)):
        assert torch.equal(a, b)


def test_int32_rows_give_the_same_plan_and_its_header_holds_the_sizes():
    args, plan = scene("photometric", "cpu")
    again = articu_ops.context_plan(args["contexts"].int(), args["mvrc"].int(), args["groups"].int(),
                                    args["target_images"].shape[0], args["source_images"].shape[0])
    assert torch.equal(plan, again)
    # Header: layout version, C, R, G, N, M, auto-mask allowed, length.
    C, R, G = (args[k].shape[0] for k in ("contexts", "mvrc", "groups"))
    N, M = args["target_images"].shape[0], args["source_images"].shape[0]
    assert plan[1:8].tolist() == [C, R, G, N, M, 1, plan.numel()]


def backward_op(kind, args, plan):
    """The kind's backward op called directly with `plan`."""
    with torch.no_grad():
        loss, _, selection = op(kind)(**args)
    grad = torch.ones_like(loss)
    rows = (args["contexts"], args["src_T_tgt"], args["K_src"], args["K_tgt_inv"], args["mvrc"], args["groups"])
    if kind == "photometric":
        return torch.ops.articu._photometric_loss_backward(
            grad, selection, args["target_images"], args["target_depth"], args["source_images"], *rows, None, None,
            1e-3, plan)
    if kind == "depth":
        return torch.ops.articu._depth_consistency_backward(
            grad, selection, args["target_depth"], args["source_depth"], *rows, None, None, 1e-3, False, True, plan)
    return torch.ops.articu._normal_consistency_backward(
        grad, selection, args["target_normals"], args["target_depth"], args["source_normals"], *rows, None, None,
        1e-3, False, True, True, plan)


@pytest.mark.parametrize("kind", KINDS)
def test_a_plan_of_other_rows_or_sizes_is_refused_naming_plan(kind):
    args, plan = scene(kind, "cpu", mvrc=True)
    _, other = scene(kind, "cpu", mvrc=False)  # no MVRC rows and fewer groups
    with pytest.raises(RuntimeError, match="argument 'plan'.*other rows or sizes"):
        op(kind)(**{**args, "plan": other})
    fewer = {**args, "contexts": args["contexts"][:-1], "src_T_tgt": args["src_T_tgt"][:-1],
             "K_src": args["K_src"][:-1], "K_tgt_inv": args["K_tgt_inv"][:-1]}
    with pytest.raises(RuntimeError, match="argument 'plan'.*other rows or sizes"):
        op(kind)(**{**fewer, "plan": plan})
    # Same row counts, another source pool size: the header tells (read for free on the CPU).
    N, M = plan[4].item(), plan[5].item()
    other_pool = articu_ops.context_plan(args["contexts"], args["mvrc"], args["groups"], N, M + 1,
                                         allow_automask=kind == "photometric")
    with pytest.raises(RuntimeError, match="argument 'plan' was built for .* sources"):
        op(kind)(**{**args, "plan": other_pool})
    with pytest.raises(RuntimeError, match="argument 'plan' must be a 1-D int32 tensor"):
        op(kind)(**{**args, "plan": plan.long()})
    # The backward checks the plan it is given as well.
    with pytest.raises(RuntimeError, match="argument 'plan'.*other rows or sizes"):
        backward_op(kind, args, other)
    assert all(torch.isfinite(g).all() for g in backward_op(kind, args, plan))


def test_a_consistency_op_refuses_a_plan_that_allows_the_auto_mask():
    args, _ = scene("depth", "cpu")
    plan = articu_ops.context_plan(args["contexts"], args["mvrc"], args["groups"], args["target_depth"].shape[0],
                                   args["source_depth"].shape[0], allow_automask=True)
    with pytest.raises(RuntimeError, match="argument 'plan' was built with allow_automask=True"):
        articu_ops.depth_consistency(**{**args, "plan": plan})


def test_context_plan_checks_its_rows():
    args, _ = scene("photometric", "cpu")
    bad = args["contexts"].clone()
    bad[0, 1] = 10**6
    with pytest.raises(RuntimeError, match="articu::context_plan: contexts\\[0, 1\\] \\(source\\) must be in"):
        articu_ops.context_plan(bad, args["mvrc"], args["groups"], 4, 12)
    with pytest.raises(RuntimeError, match="groups\\[0, 1\\] \\(automask\\) must be 0"):
        groups = args["groups"].clone()
        groups[0] = torch.tensor([0, 1, 0])
        articu_ops.context_plan(args["contexts"], args["mvrc"], groups, 4, 12, allow_automask=False)
    with pytest.raises(RuntimeError, match="argument 'n_targets' must be >= 0"):
        articu_ops.context_plan(args["contexts"], args["mvrc"], args["groups"], -1, 12)
    # Flags that an int would wrap to a valid value (2^32 + 1 -> 1) are refused as given.
    for col, name in ((0, "reduce"), (1, "automask"), (2, "padding")):
        groups = args["groups"].clone()
        groups[0, col] = 2**32 + 1
        with pytest.raises(RuntimeError, match=f"groups\\[0, {col}\\] \\({name}\\) must be .*got 4294967297"):
            articu_ops.context_plan(args["contexts"], args["mvrc"], groups, 4, 12)
        with pytest.raises(RuntimeError, match=f"groups\\[0, {col}\\] \\({name}\\)"):
            articu_ops.photometric_loss(**{**args, "groups": groups})


@pytest.mark.parametrize("kind", KINDS)
def test_opcheck_with_a_plan(device, kind):
    args, plan = scene(kind, device)
    rows = (args["contexts"], args["src_T_tgt"], args["K_src"], args["K_tgt_inv"], args["mvrc"], args["groups"])
    if kind == "photometric":
        torch.library.opcheck(torch.ops.articu.photometric_loss.default,
                              (args["target_images"], args["target_depth"], args["source_images"], *rows),
                              {"plan": plan})
    elif kind == "depth":
        torch.library.opcheck(torch.ops.articu.depth_consistency.default,
                              (args["target_depth"], args["source_depth"], *rows), {"plan": plan})
    else:
        torch.library.opcheck(torch.ops.articu.normal_consistency.default,
                              (args["target_normals"], args["target_depth"], args["source_normals"], *rows),
                              {"plan": plan})
    torch.library.opcheck(torch.ops.articu.context_plan.default,
                          (args["contexts"], args["mvrc"], args["groups"], plan[4].item(), plan[5].item(),
                           kind == "photometric"))


def test_compile_with_a_prebuilt_plan():
    args, plan = scene("normal", "cpu", grad=False)

    def objective(a, p):
        loss, valid, _ = articu_ops.normal_consistency(**a, plan=p)
        return articu_ops.masked_mean(loss, valid)

    compiled = torch.compile(objective, fullgraph=True, backend="aot_eager")
    torch.testing.assert_close(compiled(args, plan), objective(args, None))


@pytest.mark.skipif(not torch.cuda.is_available(), reason="no CUDA device")
@pytest.mark.parametrize("kind", KINDS)
@pytest.mark.parametrize("deterministic", [False, True])
def test_cuda_step_with_a_prebuilt_plan_never_synchronises(kind, deterministic):
    if kind == "photometric" and deterministic:
        pytest.skip("the photometric op has no deterministic switch (always deterministic)")
    args, plan = scene(kind, "cuda", mvrc=True)
    if kind != "photometric":
        args["deterministic"] = deterministic
    w = torch.randn(args["groups"].shape[0], 1, 10, 14, dtype=torch.float64, device="cuda")
    torch.cuda.synchronize()
    torch.cuda.set_sync_debug_mode("error")
    try:
        out, grads = outputs_and_grads(kind, {**args, "plan": plan}, w)
    finally:
        torch.cuda.set_sync_debug_mode("default")
    want, want_grads = outputs_and_grads(kind, args, w)
    for a, b in zip((*out, *grads), (*want, *want_grads)):
        if deterministic or kind == "photometric" or not a.is_floating_point():
            assert torch.equal(a, b)
        else:   # float atomics: the scattered source gradient may differ in the last bits
            torch.testing.assert_close(a, b, rtol=1e-12, atol=1e-12)


def test_the_docstring_example_runs():
    import doctest

    import articu_ops.ops
    tests = [t for t in doctest.DocTestFinder().find(articu_ops.ops) if t.name.endswith(".context_plan")]
    runner = doctest.DocTestRunner()
    for t in tests:
        runner.run(t)
    assert tests and tests[0].examples and runner.failures == 0
