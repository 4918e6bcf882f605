"""hierface: hierarchical image-based talking heads after Cosker (2005).

The package follows the thesis's four processes, one sub-package each:
acquire (``io``, ``corpus``, ``landmarks``), learn (``models``, ``hierarchy``,
``speech``, ``synthesis``), synthesise (``synthesis``) and reconstruct
(``render``), with ``evaluation`` and ``mcgurk`` on top.
"""

__version__ = "0.1.0"

from hierface.errors import HierfaceError  # noqa: E402

__all__ = ["HierfaceError", "__version__"]
