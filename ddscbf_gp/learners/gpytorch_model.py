"""The gpytorch side of the GP learner (imported lazily; prediction needs none of it): the ARD
RBF / Matérn-5/2 ``ScaleKernel``, the mean, the heteroscedastic ``FixedNoiseGaussianLikelihood``, the
exact (``ExactGP``) and variational (``ApproximateGP``) modules, and moving hyper-parameters in and out.
"""

from __future__ import annotations

import torch
from torch import Tensor

__all__ = [
    "LENGTHSCALE_BOUNDS",
    "ADDITIONAL_NOISE_FLOOR",
    "SPARSE_JITTER",
    "make_kernel",
    "make_mean",
    "make_likelihood",
    "exact_module_class",
    "sparse_module_class",
    "set_hypers",
    "get_hypers",
]

#: Lengthscale bounds in the normalised (unit-cube) input space.
LENGTHSCALE_BOUNDS = (5e-3, 1e2)
#: Lower bound of the learned additional noise variance, relative to the standardised target variance.
ADDITIONAL_NOISE_FLOOR = 1e-8
#: Jitter added to K_ZZ of the sparse model (standardised units), also given to gpytorch's strategy.
SPARSE_JITTER = 1e-8


def make_kernel(kind: str, n: int):
    import gpytorch
    from gpytorch.constraints import Interval

    lc = Interval(*LENGTHSCALE_BOUNDS)
    if kind == "rbf":
        base = gpytorch.kernels.RBFKernel(ard_num_dims=n, lengthscale_constraint=lc)
    else:
        base = gpytorch.kernels.MaternKernel(nu=2.5, ard_num_dims=n, lengthscale_constraint=lc)
    return gpytorch.kernels.ScaleKernel(base)


def make_mean(kind: str):
    import gpytorch

    return gpytorch.means.ConstantMean() if kind == "constant" else gpytorch.means.ZeroMean()


def make_likelihood(noise: Tensor, learn_additional_noise: bool):
    import gpytorch
    from gpytorch.constraints import GreaterThan

    # min_fixed_noise (1e-6 in float64 by default) would silently round tiny standardised noise
    # variances up (with a warning); the learned additional noise floor keeps K̃ conditioned instead.
    with gpytorch.settings.min_fixed_noise(float_value=0.0, double_value=0.0):
        lik = gpytorch.likelihoods.FixedNoiseGaussianLikelihood(
            noise=noise,
            learn_additional_noise=learn_additional_noise,
            noise_constraint=GreaterThan(ADDITIONAL_NOISE_FLOOR),
        )
    return lik.to(torch.float64)


def exact_module_class():
    import gpytorch

    class _ExactGPModule(gpytorch.models.ExactGP):
        def __init__(self, Z, y, lik, kernel, mean):
            super().__init__(Z, y, lik)
            self.mean_module = make_mean(mean)
            self.covar_module = make_kernel(kernel, Z.shape[1])

        def forward(self, z):
            return gpytorch.distributions.MultivariateNormal(self.mean_module(z), self.covar_module(z))

    return _ExactGPModule


def sparse_module_class():
    import gpytorch
    from gpytorch.variational import CholeskyVariationalDistribution, VariationalStrategy

    class _SVGPModule(gpytorch.models.ApproximateGP):
        def __init__(self, Zi, kernel, mean):
            vd = CholeskyVariationalDistribution(Zi.shape[0])
            vs = VariationalStrategy(self, Zi, vd, learn_inducing_locations=True, jitter_val=SPARSE_JITTER)
            super().__init__(vs)
            self.mean_module = make_mean(mean)
            self.covar_module = make_kernel(kernel, Zi.shape[1])

        def forward(self, z):
            return gpytorch.distributions.MultivariateNormal(self.mean_module(z), self.covar_module(z))

    return _SVGPModule


def set_hypers(module, lik, ls: Tensor, outputscale: float, constant: float, add_noise: float | None) -> None:
    module.covar_module.base_kernel.lengthscale = ls.reshape(1, -1).clamp(
        LENGTHSCALE_BOUNDS[0] * 1.001, LENGTHSCALE_BOUNDS[1] * 0.999
    )
    module.covar_module.outputscale = torch.tensor(float(outputscale), dtype=torch.float64)
    if hasattr(module.mean_module, "constant"):
        module.mean_module.constant = torch.tensor(float(constant), dtype=torch.float64)
    if add_noise is not None and lik.second_noise_covar is not None:
        lik.second_noise = torch.tensor(
            max(float(add_noise), ADDITIONAL_NOISE_FLOOR * 1.01), dtype=torch.float64
        )


def get_hypers(module, lik) -> tuple[Tensor, float, float, float]:
    ls = module.covar_module.base_kernel.lengthscale.detach().reshape(-1).clone()
    os_ = float(module.covar_module.outputscale.detach())
    const = float(module.mean_module.constant.detach()) if hasattr(module.mean_module, "constant") else 0.0
    add = float(lik.second_noise.detach().reshape(-1)[0]) if lik.second_noise_covar is not None else 0.0
    return ls, os_, const, add
