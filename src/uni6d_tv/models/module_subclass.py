"""Turning a built torchvision module into an instance of its Uni6D subclass.

``MaskRCNN`` builds torchvision's transform and RoI heads inside ``FasterRCNN.__init__``; Uni6D
extends both, as ``MaskRCNN`` itself extends the RoI heads with its mask branch. Taking over
the built module's state keeps every setting torchvision chose and every submodule it built
(and so the random initialisation order), with no second construction and no argument copied.
"""

from typing import Type, TypeVar

from torch import nn

__all__ = ["module_as_subclass"]

ModuleT = TypeVar("ModuleT", bound=nn.Module)


def module_as_subclass(module: nn.Module, cls: Type[ModuleT]) -> ModuleT:
    """A new ``cls`` instance holding ``module``'s state; ``module`` is not to be used after.

    Args:
        module (nn.Module): the built module.
        cls (type): a subclass of ``type(module)``, whose extra state the caller then sets.

    Raises:
        TypeError: ``cls`` is not a subclass of the module's class.
    """
    if not issubclass(cls, type(module)):
        raise TypeError(f"{cls.__name__} is not a subclass of {type(module).__name__}")
    extended = cls.__new__(cls)
    # the module's registries (parameters, buffers, submodules, hooks) as fresh containers, the rest as is
    extended.__dict__.update({k: v.copy() if isinstance(v, (dict, set)) else v for k, v in vars(module).items()})
    return extended
