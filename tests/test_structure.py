"""The code's shape: which kernels compile a backward pass."""

import importlib
import pkgutil

import warp as wp

import nonprehensile.kernels

TAPED_KERNELS = {
    "nonprehensile.kernels.control": {"compute_joint_torques"},
    "nonprehensile.kernels.observations": {"compute_observations", "add_observation_noise"},
    "nonprehensile.kernels.rewards": {"compute_rewards"},
}
"""The kernels a ``wp.Tape`` runs through (tests/test_differentiable.py, test_observations.py, test_rewards.py)."""


def test_only_the_taped_kernels_compile_a_backward_pass():
    seen = set()
    for info in pkgutil.iter_modules(nonprehensile.kernels.__path__):
        module = importlib.import_module(f"nonprehensile.kernels.{info.name}")
        for name, kernel in vars(module).items():
            if not isinstance(kernel, wp.Kernel) or kernel.module.name != module.__name__:
                continue
            backward = kernel.options.get("enable_backward", kernel.module.options.get("enable_backward", True))
            taped = name in TAPED_KERNELS.get(module.__name__, ())
            assert backward == taped, f"{module.__name__}.{name}: enable_backward is {backward}"
            seen.add((module.__name__, name))
    assert {(m, k) for m, ks in TAPED_KERNELS.items() for k in ks} <= seen
