"""``dobjax export``: the sampled-data controller of a gain file as self-contained C99.

- :mod:`tuning.export.jaxpr_c`: a jaxpr translated to C, one statement per scalar element;
- :mod:`tuning.export.generate`: what is translated (the controller's sampled-data step and
  its init, as :func:`dobjax.simulate` runs them) and the C interface around it;
- :mod:`tuning.export.command`: the command (the gain file read and checked, the golden
  samples, the files written) and the checks against the Python loop (docs/export.md).
"""

from tuning.export.generate import ExportError, Generated, generate

__all__ = ["ExportError", "Generated", "generate"]
