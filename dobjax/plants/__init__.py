"""Plants the simulator, the controllers and the tuner take as an argument (docs/plants.md).

- :mod:`dobjax.plants.arm`: the telescopic arm of Section 4.1 (the default everywhere);
- :mod:`dobjax.plants.two_link`: the planar two-link arm in its textbook form;
- :class:`Plant` / :func:`make_plant`: the interface, to bring your own.
"""

from dobjax.plants import arm, two_link
from dobjax.plants.arm import ARM
from dobjax.plants.base import Plant, make_plant

__all__ = ["ARM", "Plant", "arm", "make_plant", "two_link"]
