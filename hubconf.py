"""torch.hub entry points: the two Uni6D builders, for a clone of this repository.

Example::

    model = torch.hub.load("path/to/uni6d_tv", "uni6d_resnet50_fpn", source="local", num_classes=22)

The builders take the keyword arguments of :func:`uni6d_tv.uni6d_resnet50_fpn` and download
nothing. The clone's ``src`` folder goes first on ``sys.path``, so its code is what loads
(unless ``uni6d_tv`` was already imported in the process).
"""

import os
import sys

dependencies = ["torch", "torchvision", "numpy", "cv2"]

_SRC = os.path.join(os.path.dirname(os.path.abspath(__file__)), "src")
if _SRC not in sys.path:
    sys.path.insert(0, _SRC)

from uni6d_tv.models import uni6d_resnet18_fpn, uni6d_resnet50_fpn  # noqa: E402, F401
