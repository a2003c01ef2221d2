"""Effects: one module per physical effect, registered once (see effects.base).

Built in, in the order their terms are built and summed: bending, area, tension,
area_local, push, tether, pull, volume, rear, edges, tangential (the term "friction"),
mesh, conformal, leading_edge (the lamellipodium's IRSp53 band).  Register another with
:func:`register_effect` (a subclass of :class:`Effect` with a ``Config`` model).
"""
# the import order is the registry order (terms are built and summed in it): keep it
from . import bending, area, tension, area_local, push, tether  # noqa: F401, I001 (they register)
from . import pull, volume, rear, edges, tangential, mesh, conformal, leading_edge  # noqa: F401, I001
from ..config import SceneError
from .base import EFFECTS, BuildContext, Effect, HessianShare, effect_class, register_effect

__all__ = ["EFFECTS", "BuildContext", "Effect", "HessianShare", "build_effects", "effect_class", "register_effect"]


def build_effects(configs, context: BuildContext, *, dtype=None, device=None) -> list[Effect]:
    """The Effect of each (name, config) pair, in registry order, with its terms on ``device`` in ``dtype``.

    Args:
        configs: (name, config) pairs or a mapping name -> config: a validated Config model, or a
            dict that the effect's Config validates (SceneError naming ``name.field``).
        context: the initial shape and obstacles (BuildContext).
    """
    items = dict(configs.items() if hasattr(configs, "items") else configs)
    effects = []
    for name in [n for n in EFFECTS if n in items] + [n for n in items if n not in EFFECTS]:
        cls = effect_class(name)
        config = items[name]
        if not isinstance(config, cls.Config):
            try:
                config = cls.Config.from_dict(config)
            except SceneError as err:
                raise err.within(name) from None
        effect = cls(config, context)
        for term in effect.terms.values():
            term.to(device=device, dtype=dtype)
        effects.append(effect)
    return effects
