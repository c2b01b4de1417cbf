"""Physics for D3 stability: constants (``sim_config``), mass model (``mass``, host), MuJoCo models
and canonical padded MJX models (``mjx_model``, host; their device-side layout ``leaves``),
resting-pose candidates over padded hulls (``hull``), batched MJX rollouts (``rollout`` the kernel, ``rollout_host`` initial states and launch chunks),
short-horizon tilt loss (``loss``). Importing this package does not import MuJoCo; the submodules do
when used."""


def __getattr__(name):  # lazy: keep `import jaxeval` free of MuJoCo
    if name in ("tilt_loss", "make_tilt_problem", "TiltProblem"):
        from . import loss

        return getattr(loss, name)
    raise AttributeError(name)


__all__ = ["tilt_loss", "make_tilt_problem", "TiltProblem"]
