"""Finding the controller that drives an episode from its spec, ``NAME[:ARGUMENT][?KEY=VALUE&KEY=VALUE…]``
(``scripted``, ``policy:runs/p?zero=force``).

Controllers register a factory ``factory(env, argument) -> controller`` under the entry-point group
``contactdp.controllers``, where ``argument`` is the spec after ``NAME:``; the scripted demonstrator is
one, a trained policy's runner another.
"""

from __future__ import annotations

from dataclasses import dataclass
from importlib.metadata import entry_points

from cdp_sim.extras import missing_extra_message

GROUP = "contactdp.controllers"


class ControllerError(ValueError):
    pass


@dataclass(frozen=True)
class ControllerSpec:
    """A controller spec as ``--controller`` takes it and the episodes record it. ``argument`` is what the
    controller runs (a checkpoint directory; the scripted demonstrator's settings); ``options`` are the
    ``KEY=VALUE`` pairs after ``?``, in order, a key possibly repeated."""

    name: str
    argument: str = ""
    options: tuple[tuple[str, str], ...] = ()

    @classmethod
    def parse(cls, text: str) -> ControllerSpec:
        name, _, rest = text.partition(":")
        return cls.of(name, rest)

    @classmethod
    def of(cls, name: str, argument: str | None) -> ControllerSpec:
        """The spec of controller ``name`` from its factory's argument (the spec after ``NAME:``)."""
        argument, _, query = (argument or "").partition("?")
        options = []
        for option in filter(None, query.split("&")):
            key, sep, value = option.partition("=")
            if not sep or not key:
                raise ControllerError(f"controller '{name}': option '{option}' is not KEY=VALUE")
            options.append((key, value))
        return cls(name, argument, tuple(options))

    @property
    def factory_argument(self) -> str:
        """The spec after ``NAME:``: what the registered factory receives."""
        query = "&".join(f"{key}={value}" for key, value in self.options)
        return self.argument + (f"?{query}" if query else "")

    def __str__(self) -> str:
        rest = self.factory_argument
        return f"{self.name}:{rest}" if rest else self.name

    def values(self, key: str) -> list[str]:
        """The values of every option ``key``, in order."""
        return [value for k, value in self.options if k == key]


def available_controllers() -> list[str]:
    return sorted(ep.name for ep in entry_points(group=GROUP))


def registered(spec: str | ControllerSpec) -> ControllerSpec:
    """The spec, parsed, of a registered controller; ControllerError for another name."""
    spec = ControllerSpec.parse(spec) if isinstance(spec, str) else spec
    if spec.name not in available_controllers():
        raise ControllerError(f"unknown controller '{spec.name}' (available: {', '.join(available_controllers())})")
    return spec


def controller_factory(spec: str | ControllerSpec):
    """The registered factory for a controller spec, bound to its argument: ``make(env) -> controller``.

    Load it before creating an environment: a factory that imports torch (the policy runner) would
    otherwise load CUDA/triton libraries into a process that already holds an EGL context, which
    crashes some Mesa builds.
    """
    spec = registered(spec)
    try:
        factory = next(ep for ep in entry_points(group=GROUP) if ep.name == spec.name).load()
    except ModuleNotFoundError as err:  # a controller of an extra this install lacks (policy: torch)
        if (missing := missing_extra_message(err)) is None:
            raise
        raise ControllerError(f"controller '{spec.name}': {missing}") from None

    def make(env):
        try:
            return factory(env, spec.factory_argument or None)
        except (ValueError, OSError) as err:
            raise ControllerError(f"controller '{spec}': {err}") from None

    return make
