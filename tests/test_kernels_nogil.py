"""The LWPR, SOGP and RLS numba kernels release the GIL, so that predict (another thread) never waits
behind a learner update in progress (issue 4: "predict never waits for learning")."""
from numba.core.registry import CPUDispatcher

from ffcomp.service import compensator_kernels
from ffcomp.service.learners import _lwpr_kernels, _sogp_kernels, rls


def _kernels(module):
    return {name: f for name, f in vars(module).items() if isinstance(f, CPUDispatcher)}


def test_every_learner_kernel_is_nogil():
    for module, entry_points in ((_lwpr_kernels, {"update", "predict_mean", "predict_conf"}),
                                 (_sogp_kernels, {"predict_mean", "predict_std", "remove_bv"}),
                                 (rls, {"predict_into", "update"}),
                                 (compensator_kernels, {"predict_step", "learn_step"})):
        kernels = _kernels(module)
        assert entry_points <= set(kernels), f"{module.__name__}: kernels missing: {entry_points - set(kernels)}"
        holding = sorted(name for name, f in kernels.items() if not f.targetoptions.get("nogil"))
        assert not holding, f"{module.__name__}: these kernels hold the GIL: {holding}"
