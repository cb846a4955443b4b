"""Finding the controller that drives an episode: ``NAME`` or ``NAME:ARGUMENT`` (e.g. ``policy:ckpt/``).

Controllers register a factory ``factory(env, argument) -> controller`` under the entry-point group
``contactdp.controllers``; the scripted demonstrator is one, a trained policy's runner another.
"""

from __future__ import annotations

from importlib.metadata import entry_points

GROUP = "contactdp.controllers"


class ControllerError(ValueError):
    pass


def available_controllers() -> list[str]:
    return sorted(ep.name for ep in entry_points(group=GROUP))


def controller_factory(spec: str):
    """The registered factory for ``NAME[:ARGUMENT]`` and its argument.

    Load it before creating an environment: a factory that imports torch (the policy runner) would
    otherwise load CUDA/triton libraries into a process that already holds an EGL context, which
    crashes some Mesa builds.
    """
    name, _, argument = spec.partition(":")
    found = [ep for ep in entry_points(group=GROUP) if ep.name == name]
    if not found:
        raise ControllerError(f"unknown controller '{name}' (available: {', '.join(available_controllers())})")
    factory = found[0].load()

    def make(env):
        try:
            return factory(env, argument or None)
        except (ValueError, OSError) as err:
            raise ControllerError(f"controller '{spec}': {err}") from None

    return make
