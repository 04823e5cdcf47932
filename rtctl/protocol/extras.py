"""Optional dependencies: which extra of the ``rtctl`` distribution brings which modules.

The control service (``rtctl run``, the consoles, ``send``, the simulator) needs only the core
dependencies of pyproject.toml.  Speech, imaging, the AR view and the cameras are extras; a
feature used without its extra fails where it is used with one sentence naming what to install
(:func:`require_extra`), not with a traceback from deep inside an import.  The table below and
pyproject.toml's ``[project.optional-dependencies]`` name the same distributions
(tests/test_extras.py).
"""

from __future__ import annotations

import importlib.util

# extra -> {module imported by the project: distribution that installs it}
EXTRAS: dict[str, dict[str, str]] = {
    "speech": {
        "torch": "torch",
        "pocketsphinx": "pocketsphinx",
        "sounddevice": "sounddevice",
        "soundfile": "soundfile",
        "onnxruntime": "onnxruntime",
        "openwakeword": "openwakeword",  # only its ONNX feature models are used (speech/embedding.py)
    },
    "camera": {
        "cv2": "opencv-python-headless",
        "matplotlib": "matplotlib",  # the calibration's reprojection-error chart
    },
    "imaging": {
        "SimpleITK": "SimpleITK",
        "skimage": "scikit-image",
        "pydicom": "pydicom",
        "trimesh": "trimesh",
        "fast_simplification": "fast-simplification",
        "tqdm": "tqdm",
        "cv2": "opencv-python-headless",  # the median denoising
    },
    "ar": {
        "websockets": "websockets",
        "cryptography": "cryptography",  # a self-signed certificate for `rtctl ar --https`
    },
}
# an extra that builds on others (pyproject.toml: ar = ["rtctl[imaging]", ...])
INCLUDES: dict[str, tuple[str, ...]] = {"ar": ("imaging",)}


class MissingExtra(ImportError):
    """A feature used without the optional dependencies it needs; the message says what to install."""


def missing_modules(extra: str) -> list[str]:
    """The modules of ``extra`` (and of the extras it includes) that cannot be imported here."""
    if extra not in EXTRAS:
        raise KeyError(f"no extra {extra!r}; extras: {', '.join(EXTRAS)}")
    names = [m for e in (*INCLUDES.get(extra, ()), extra) for m in EXTRAS[e]]
    missing = []
    for name in dict.fromkeys(names):
        try:
            found = importlib.util.find_spec(name) is not None
        except (ImportError, ValueError):  # a finder that refuses the name, a broken half-import
            found = False
        if not found:
            missing.append(name)
    return missing


def install_hint(extra: str) -> str:
    """The pip command that installs ``extra``."""
    return f"pip install 'rtctl[{extra}]' (from a checkout: pip install -e '.[{extra}]')"


def require_extra(feature: str, *extras: str) -> None:
    """Raise :class:`MissingExtra` naming ``feature`` and the install command if an extra is missing.

    Checks that the modules can be found without importing them, so it costs no start-up time.
    """
    for extra in extras:
        missing = missing_modules(extra)
        if missing:
            raise MissingExtra(
                f"{feature} needs the optional {extra} dependencies ({', '.join(missing)} not installed): "
                f"{install_hint(extra)}"
            )
