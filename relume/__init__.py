"""relume: superresolution reflectance fields (Fuchs, Blanz, Lensch, Seidel, EG 2007).

Load a capture, relight it with classic models or with the upsampled field, and measure any
method against held-out light directions.
"""

from relume.executor import use_workqueue_layer

# The pipeline forks worker processes after numba's parallel kernels have run; GNU OpenMP, the
# default threading layer where it is installed, aborts on that. numba's own workqueue layer is
# fork-safe, and with a few cores it loses nothing. Set here, before any relume kernel runs,
# whatever NUMBA_THREADING_LAYER says and whether or not numba was imported first.
use_workqueue_layer()

from relume.errors import CaptureError, ModelError  # noqa: E402
from relume.field import ReflectanceField  # noqa: E402

__version__ = "0.1.0"

__all__ = ["CaptureError", "ModelError", "ReflectanceField", "fit", "load", "load_model", "save",
           "__version__"]


def load(path, **options):
    """Load a capture (RTI folder, photometric-stereo folder, light file or zarr store).

    See :func:`relume.capture.load` for the options.
    """
    from relume.capture import load as _load

    return _load(path, **options)


def save(field, path, **options):
    """Write a field as an RTI folder or a zarr store; see :func:`relume.capture.save`."""
    from relume.capture import save as _save

    return _save(field, path, **options)


def fit(field, method="linear", **params):
    """Fit a relighting model to a capture: ``relume.fit(field, "superres", config=...)``.

    See :func:`relume.relight.fit` for the methods and their parameters.
    """
    from relume.relight import fit as _fit

    return _fit(field, method, **params)


def load_model(path, **options):
    """Read a model folder written by ``relume fit`` or ``SuperresModel.save``; see
    :func:`relume.model.load_model`."""
    from relume.model import load_model as _load_model

    return _load_model(path, **options)
