"""Soft imports of the optional packages, each behind a named extra.

The package imports without any of them; a feature that needs one calls :func:`require`
when it is used, and a missing package (or a missing system library under it) becomes one
line naming what to install.

============  ==========================================  ================
package       enables                                     extra
============  ==========================================  ================
pymeshlab     ``--repair`` (clean + isotropic remeshing)  ``[remesh]``
open3d        ``acapkit view`` (an interactive window)    ``[viz]``
tensorboard   event files from ``dsgnet train``           ``[tensorboard]``
torch         ``dsgnet``                                  ``[torch]``
distributed   ``preprocess --executor dask``              ``[dask]``
============  ==========================================  ================
"""

import importlib
import re

from acapkit.errors import AcapkitError

#: system libraries that wheels load and Debian packages that bring them
_SYSTEM_LIBRARIES = {"libusb-1.0": "libusb-1.0-0", "libGL": "libgl1", "libgomp": "libgomp1", "libEGL": "libegl1"}


class MissingExtra(AcapkitError, ImportError):
    """An optional package, or a system library it loads, is not installed."""


def require(module, extra, purpose):
    """Import ``module`` or raise :class:`MissingExtra` with one line saying what to install.

    Parameters
    ----------
    module : str     e.g. ``"open3d"``
    extra : str      the acapkit extra that installs it, e.g. ``"viz"``
    purpose : str    what needs it, e.g. ``"acapkit view"``

    Returns
    -------
    the imported module
    """
    try:
        return importlib.import_module(module)
    except ImportError as exc:
        missing = getattr(exc, "name", None)
        if isinstance(exc, ModuleNotFoundError) and missing and missing.split(".")[0] == module.split(".")[0]:
            raise MissingExtra(f"{purpose} needs {module}: pip install 'acapkit[{extra}]'") from None
        library = re.search(r"(lib[\w.+-]*?)\.so", str(exc))
        name = library.group(1) if library else str(exc)
        package = next((deb for lib, deb in _SYSTEM_LIBRARIES.items() if name.startswith(lib)), None)
        hint = f"apt-get install {package}" if package else "install the system library it names"
        raise MissingExtra(f"{purpose}: {module} is installed but cannot load the system library {name} "
                           f"({hint})") from None  # fmt: skip
