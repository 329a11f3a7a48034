"""Relighting models and light kinds (METHOD.md, "Output and relighting").

Every classic relighting model is linear in the input images. A model therefore has

- ``coefficients``: ``k`` coefficient images, shape (k, H, W, C), float32 (the input images
  themselves for ``nearest``, ``linear`` and ``rbf``; least-squares fits for ``ptm`` and
  ``hsh*``), and
- ``basis(directions)``: the weights (q, k) of those images for point lights from query
  directions,

so that a point light is ``basis(d) @ coefficients`` and any light made of many directions
(a disc, an environment map) is ``(weights @ basis(directions)) @ coefficients``
(:meth:`RelightingModel.render_weighted`).

Usage::

    model = fit(field, method="linear")
    image = model.render([0.3, 0.2, 0.93])        # (H, W, C) float32, linear
    image = render_disc(model, [0, 0, 1], 10.0)   # disc light of 10 degrees radius
    image = render_envmap(model, envmap)          # lat-long HDR environment

Dome captures (``field.full_sphere`` False) have no information below the horizon: every model's
basis rows are zero there, so such light contributes nothing.

Fitting space of the RTI models. RTIBuilder, Relight and RTIViewer fit PTM, HSH and RBF to the
*encoded* (sRGB) pixel values, and the field's reference numbers for these models are measured
that way. ``ptm``, ``hsh2``, ``hsh3`` and ``rbf`` therefore default to ``space="srgb"``: the
coefficients model encoded values (the sRGB curve extended beyond 1 so HDR input is not
clipped) and a rendering is decoded back to linear radiance. Such a model is no longer linear in
radiance, so its area and environment lights sum decoded point-light images (fewer quadrature
samples, see ``quadrature_spacing_deg``). ``space="linear"`` fits linear radiance instead; on
SynthRTI that is 3-8 dB worse for these models (ringing around highlights), see the issue notes.
``nearest`` and ``linear`` always blend linear light.
"""

from __future__ import annotations

import warnings

import numpy as np
import scipy.sparse
from scipy.spatial import cKDTree

from relume import sphere
from relume.color import srgb_decode_extended, srgb_encode_extended
from relume.errors import CaptureError, ModelError, OptionError, UserError
from relume.field import ReflectanceField

__all__ = [
    "HSHModel",
    "LinearModel",
    "METHODS",
    "MODELS",
    "NearestModel",
    "STREAMING_METHODS",
    "PTMModel",
    "RBFModel",
    "RelightingModel",
    "disc_samples",
    "envmap_directions",
    "expose",
    "fit",
    "map_power",
    "render_disc",
    "render_envmap",
    "render_point",
]

_CHUNK = 4096  # query directions per block when summing weighted bases


# --------------------------------------------------------------------------------------------
# The shared machinery
# --------------------------------------------------------------------------------------------

class RelightingModel:
    """Base class: a relighting model linear in its coefficient images.

    Subclasses set ``coefficients`` in ``__init__`` and implement :meth:`_basis`.

    Parameters
    ----------
    field : ReflectanceField
        The capture to model.

    Attributes
    ----------
    name : str
        The method name in :data:`MODELS`.
    directions : ndarray, shape (n, 3)
        The capture's light directions.
    full_sphere : bool
        Whether the capture covers both hemispheres.
    zero_below_horizon : bool
        Whether basis rows of directions with z <= 0 are zero (dome captures).
    coefficients : ndarray, shape (k, H, W, C), float32
        The model's coefficient images (for :data:`STREAMING_METHODS` of a capture left on
        disk, its lazy zarr array, read one image at a time).

    Notes
    -----
    ``basis(d) = _basis(d) @ _mix`` where ``_mix`` is an optional (r, k) matrix shared by all
    queries (the RBF's inverted system); :meth:`combine` applies it once after summing, so a
    weighted sum over many directions costs ``O(q r + r k)`` instead of ``O(q r k)``.
    """

    name = "base"
    hemispherical = False
    _mix: np.ndarray | None = None
    #: what the coefficients model: "linear" radiance, or "srgb" encoded values
    space = "linear"
    #: quadrature spacing of area lights; encoded models render each sample, so use fewer
    quadrature_spacing_deg = 1.0

    def __init__(self, field: ReflectanceField) -> None:
        if self.hemispherical and field.full_sphere:
            raise ModelError(
                f"{self.name} is a hemispherical model and cannot represent a full-sphere "
                "capture (lights on both hemispheres); use 'linear', 'nearest' or 'rbf'")
        self.directions = sphere.normalize(field.directions)
        self.full_sphere = field.full_sphere
        self.zero_below_horizon = not field.full_sphere
        self.coefficients: np.ndarray = np.zeros((0,) + field.shape, dtype=np.float32)

    @property
    def k(self) -> int:
        """Number of coefficient images."""
        return self.coefficients.shape[0]

    @property
    def shape(self) -> tuple[int, int, int]:
        """Image shape ``(H, W, C)``."""
        return tuple(self.coefficients.shape[1:])  # type: ignore[return-value]

    def _basis(self, q: np.ndarray):
        """Basis rows (q, k) for unit queries above the horizon (dense or sparse)."""
        raise NotImplementedError

    def _active(self, q: np.ndarray) -> np.ndarray:
        """Queries the model has information for: all of them, or z > 0 for a dome."""
        return q[:, 2] > 0 if self.zero_below_horizon else np.ones(len(q), dtype=bool)

    def _basis_block(self, q: np.ndarray) -> scipy.sparse.csr_matrix | np.ndarray:
        """Basis rows of a block of queries, zero where the model has no information."""
        active = self._active(q)
        if active.all():
            return self._basis(q)
        width = self.k if self._mix is None else self._mix.shape[0]
        rows = self._basis(q[active]) if active.any() else np.zeros((0, width))
        if scipy.sparse.issparse(rows):
            select = scipy.sparse.csr_matrix(
                (np.ones(active.sum()), (np.flatnonzero(active), np.arange(active.sum()))),
                shape=(len(q), active.sum()))
            return (select @ rows).tocsr()
        out = np.zeros((len(q), width))
        out[active] = rows
        return out

    def basis(self, directions: np.ndarray) -> np.ndarray:
        """Weights of the coefficient images for point lights from ``directions``.

        Parameters
        ----------
        directions : array_like, shape (q, 3) or (3,)
            Light directions (normalised here).

        Returns
        -------
        ndarray, shape (q, k), float64
            Zero rows below the horizon for dome captures.
        """
        b = self._basis_block(sphere.normalize(np.atleast_2d(directions)))
        b = b.toarray() if scipy.sparse.issparse(b) else np.asarray(b)
        return b if self._mix is None else b @ self._mix

    def combine(self, directions: np.ndarray, weights: np.ndarray) -> np.ndarray:
        """``weights.T @ basis(directions)``, blockwise so that memory stays bounded.

        Parameters
        ----------
        directions : array_like, shape (q, 3)
        weights : array_like, shape (q,) or (q, m)
            One weight per direction, or ``m`` columns of them (e.g. colour channels).

        Returns
        -------
        ndarray, shape (k,) or (k, m), float64
        """
        q = sphere.normalize(np.atleast_2d(directions))
        w = np.asarray(weights, dtype=np.float64)
        vector = w.ndim == 1
        w = w[:, None] if vector else w
        if w.ndim != 2 or len(w) != len(q):
            raise ValueError(f"{len(q)} directions but weights of shape {np.shape(weights)}")
        total = np.zeros((self.k if self._mix is None else self._mix.shape[0], w.shape[1]))
        for start in range(0, len(q), _CHUNK):
            b = self._basis_block(q[start:start + _CHUNK])
            total += b.T @ w[start:start + _CHUNK]
        if self._mix is not None:
            total = self._mix.T @ total
        return total[:, 0] if vector else total

    def apply(self, coefficient_weights: np.ndarray) -> np.ndarray:
        """Image from weights of the coefficient images.

        Parameters
        ----------
        coefficient_weights : array_like, shape (k,) or (k, m)
            ``m`` is 1 or a number of channels: column ``c`` weights channel ``c`` (a single
            channel capture under ``m`` coloured weights gives an ``m``-channel image).

        Returns
        -------
        ndarray, shape (H, W, C'), float32
        """
        w = np.asarray(coefficient_weights, dtype=np.float64)
        coeffs = self.coefficients
        if not isinstance(coeffs, np.ndarray):
            return self._apply_streamed(w)
        if w.ndim == 1 or w.shape[1] == 1:
            return np.tensordot(w.reshape(-1).astype(np.float32), coeffs, axes=(0, 0))
        channels = _broadcast_channels(self.shape[2], w.shape[1])
        out = np.empty(self.shape[:2] + (channels,), dtype=np.float32)
        for c in range(channels):
            wc = w[:, min(c, w.shape[1] - 1)].astype(np.float32)
            out[..., c] = np.tensordot(wc, coeffs[..., min(c, self.shape[2] - 1)], axes=(0, 0))
        return out

    def _apply_streamed(self, w: np.ndarray) -> np.ndarray:
        """:meth:`apply` for coefficient images left on disk (a lazy zarr array, issue 14):
        only the images with a non-zero weight are read, one at a time."""
        w = w.reshape(len(w), -1)
        field_channels = self.shape[2]
        channels = field_channels if w.shape[1] == 1 else \
            _broadcast_channels(field_channels, w.shape[1])
        out = np.zeros(self.shape[:2] + (channels,), dtype=np.float32)
        for k in np.flatnonzero(np.any(w != 0, axis=1)):
            image = np.asarray(self.coefficients[k], dtype=np.float32)
            for c in range(channels):
                out[..., c] += (np.float32(w[k, min(c, w.shape[1] - 1)])
                                * image[..., min(c, field_channels - 1)])
        return out

    def render(self, direction: np.ndarray) -> np.ndarray:
        """Image under a point light (a distant light of unit power) from ``direction``.

        Parameters
        ----------
        direction : array_like, shape (3,) or (q, 3)

        Returns
        -------
        ndarray, shape (H, W, C) (or (q, H, W, C) for several directions), float32, linear
        """
        d = np.asarray(direction, dtype=np.float64)
        b = self.basis(d).astype(np.float32)
        if isinstance(self.coefficients, np.ndarray):
            images = np.tensordot(b, self.coefficients, axes=(1, 0))
        else:
            images = np.stack([self._apply_streamed(row) for row in b])
        if self.space == "srgb":
            images = np.maximum(srgb_decode_extended(images), 0.0).astype(np.float32)
        return images[0] if d.ndim == 1 else images

    def render_weighted(self, directions: np.ndarray, weights: np.ndarray) -> np.ndarray:
        """Image under many point lights: ``(weights @ basis(directions)) @ coefficients``.

        The one primitive of the light kinds (disc, environment map).

        Parameters
        ----------
        directions : array_like, shape (q, 3)
        weights : array_like, shape (q,) or (q, m)
            Power of each point light (``m`` columns: per channel).

        Returns
        -------
        ndarray, shape (H, W, C'), float32
        """
        if self.space == "linear":
            return self.apply(self.combine(directions, weights))
        return self._sum_decoded(directions, weights)

    def _sum_decoded(self, directions: np.ndarray, weights: np.ndarray,
                     block: int = 32) -> np.ndarray:
        """``sum_i weights_i * render(directions_i)`` for models of encoded values."""
        q = np.atleast_2d(np.asarray(directions, dtype=np.float64))
        w = np.asarray(weights, dtype=np.float64)
        w = w[:, None] if w.ndim == 1 else w
        channels = _broadcast_channels(self.shape[2], w.shape[1])
        out = np.zeros(self.shape[:2] + (channels,), dtype=np.float64)
        for start in range(0, len(q), block):
            images = self.render(q[start:start + block])           # (b, H, W, C)
            wb = w[start:start + block]
            for c in range(channels):
                out[..., c] += np.tensordot(wb[:, min(c, wb.shape[1] - 1)],
                                            images[..., min(c, self.shape[2] - 1)], axes=(0, 0))
        return out.astype(np.float32)

    def __repr__(self) -> str:
        return f"<{type(self).__name__} {self.name}: {self.k} coefficient images of {self.shape}>"


def _broadcast_channels(field_channels: int, light_channels: int) -> int:
    """Channels of a capture with ``field_channels`` lit by ``light_channels``."""
    if field_channels == light_channels or 1 in (field_channels, light_channels):
        return max(field_channels, light_channels)
    raise ValueError(f"cannot light a {field_channels}-channel capture with "
                     f"{light_channels}-channel light")


# --------------------------------------------------------------------------------------------
# Interpolating models: the coefficient images are the input images
# --------------------------------------------------------------------------------------------

#: Methods whose coefficient images are the capture's own, so that a capture left on disk (a
#: lazy zarr array, :func:`relume.capture.load_zarr`) is read an image at a time as a render
#: needs it, never held whole.
STREAMING_METHODS = ("nearest", "linear")


def coefficient_images(images) -> np.ndarray:
    """The capture's images as the coefficient images of an interpolating model: float32 in
    memory, or -- a lazy array-like such as a zarr array -- left where they are, read one at a
    time by :meth:`RelightingModel.apply` (:data:`STREAMING_METHODS`)."""
    if isinstance(images, np.ndarray) or not hasattr(images, "shape"):
        return np.asarray(images, dtype=np.float32)
    return images


class NearestModel(RelightingModel):
    """Nearest light: weight 1 on the input direction closest to the query.

    Parameters
    ----------
    field : ReflectanceField
    """

    name = "nearest"

    def __init__(self, field: ReflectanceField) -> None:
        super().__init__(field)
        self.coefficients = coefficient_images(field.images)
        self._tree = cKDTree(self.directions)

    def _basis(self, q: np.ndarray) -> scipy.sparse.csr_matrix:
        _, idx = self._tree.query(q, k=1)
        return scipy.sparse.csr_matrix((np.ones(len(q)), (np.arange(len(q)), idx)),
                                       shape=(len(q), self.k))


class LinearModel(RelightingModel):
    """Linear blending on the spherical triangulation, in linear light (METHOD.md baseline).

    Barycentric "hat" weights of :func:`relume.sphere.barycentric_weights` on the triangulation
    of the capture's directions (dome: with the virtual south pole).

    Parameters
    ----------
    field : ReflectanceField
    below_horizon : {"zero", "clamp"}, default "zero"
        Dome captures: "zero" gives below-horizon lights no effect; "clamp" uses the nearest
        facet's clamped weights (as for directions below the lowest ring).
    """

    name = "linear"

    def __init__(self, field: ReflectanceField, below_horizon: str = "zero") -> None:
        super().__init__(field)
        self.coefficients = coefficient_images(field.images)
        self.triangulation = sphere.triangulate(self.directions, full_sphere=self.full_sphere)
        self.below_horizon = below_horizon
        self.zero_below_horizon = below_horizon == "zero" and not self.full_sphere
        if below_horizon not in ("zero", "clamp"):
            raise ValueError(f"below_horizon must be 'zero' or 'clamp', got {below_horizon!r}")

    def _basis(self, q: np.ndarray) -> scipy.sparse.csr_matrix:
        return sphere.weight_matrix(self.triangulation, q, below_horizon=self.below_horizon)


class RBFModel(RelightingModel):
    """Gaussian radial basis interpolation with normalised weights.

    With ``g_i(d) = exp(-|d - d_i|^2 / (2 sigma^2))`` and normalised weights
    ``phi_i(d) = g_i(d) / sum_j g_j(d)``, the model is ``f(d) = sum_i phi_i(d) c_i``. The
    coefficients ``c`` make it interpolate the samples: ``(Phi + lambda I) c = R`` with
    ``Phi[j, i] = phi_i(d_j)``. As ``c = A R`` with ``A = (Phi + lambda I)^-1``, the model is
    linear in the input images: ``basis(d) = phi(d) @ A`` and the coefficient images are the
    input images (k = n).

    Choice of sigma: ``sigma_factor`` times the mean angular (chord) distance from each input
    direction to its nearest neighbour. Factor 1 makes each Gaussian reach its neighbours
    (weight exp(-1/2) there) so the interpolant is smooth between samples, while the system stays
    well conditioned enough for the small Tikhonov term.

    Parameters
    ----------
    field : ReflectanceField
    sigma : float, optional
        Gaussian width as a chord length on the unit sphere (about the angle in radians).
    sigma_factor : float, default 1.0
        Used when ``sigma`` is not given (see above).
    regularisation : float, default 1e-6
        Tikhonov term ``lambda`` added to the diagonal of the (normalised) system.
    """

    name = "rbf"

    def __init__(self, field: ReflectanceField, sigma: float | None = None,
                 sigma_factor: float = 1.0, regularisation: float = 1e-6,
                 space: str = "srgb") -> None:
        super().__init__(field)
        _set_space(self, space)
        self.coefficients = _in_space(field.images, self.space)
        if sigma is None:
            chord, _ = cKDTree(self.directions).query(self.directions, k=2)
            sigma = sigma_factor * float(np.mean(chord[:, 1]))
        if not sigma > 0:
            raise ValueError(f"rbf sigma must be positive, got {sigma}")
        self.sigma = float(sigma)
        self.regularisation = float(regularisation)
        system = self._phi(self.directions) + self.regularisation * np.eye(len(self.directions))
        self._mix = np.linalg.inv(system)

    def _phi(self, q: np.ndarray) -> np.ndarray:
        """Normalised Gaussian weights (q, n); computed relative to each row's nearest centre."""
        d2 = np.clip(2.0 - 2.0 * (q @ self.directions.T), 0.0, None)  # |q - d_i|^2, unit vectors
        g = np.exp(-(d2 - d2.min(axis=1, keepdims=True)) / (2.0 * self.sigma**2))
        return g / g.sum(axis=1, keepdims=True)

    def _basis(self, q: np.ndarray) -> np.ndarray:
        return self._phi(q)  # times the inverted system, self._mix, see RelightingModel


# --------------------------------------------------------------------------------------------
# Fitted models: least-squares coefficient images
# --------------------------------------------------------------------------------------------

def _least_squares(design: np.ndarray, images: np.ndarray, chunk: int | None = None
                   ) -> np.ndarray:
    """Per-pixel least squares ``min |design @ c - images|``, one pseudo-inverse for all pixels.

    Solved in float64 in blocks of pixels, stored as float32.

    Parameters
    ----------
    design : ndarray, shape (n, k)
    images : ndarray, shape (n, H, W, C)
    chunk : int, optional
        Pixel values per block; default keeps a float64 block near 256 MB.

    Returns
    -------
    ndarray, shape (k, H, W, C), float32
    """
    pinv = np.linalg.pinv(design.astype(np.float64))
    flat = images.reshape(len(images), -1)
    chunk = max(1, (1 << 25) // len(images)) if chunk is None else int(chunk)
    out = np.empty((design.shape[1], flat.shape[1]), dtype=np.float32)
    for start in range(0, flat.shape[1], chunk):
        out[:, start:start + chunk] = pinv @ flat[:, start:start + chunk].astype(np.float64)
    return out.reshape((design.shape[1],) + images.shape[1:])


def _set_space(model: RelightingModel, space: str) -> None:
    """Set the fitting space of an RTI model (see the module docstring)."""
    if space not in ("srgb", "linear"):
        raise ValueError(f"space must be 'srgb' or 'linear', got {space!r}")
    model.space = space
    model.quadrature_spacing_deg = 3.0 if space == "srgb" else 1.0


def _in_space(images: np.ndarray, space: str) -> np.ndarray:
    """The images as the model sees them: linear radiance or extended-sRGB encoded."""
    if space == "linear":
        return np.asarray(images, dtype=np.float32)
    return srgb_encode_extended(images).astype(np.float32)


class FittedModel(RelightingModel):
    """A hemispherical model fitted by least squares to a fixed function basis.

    ``space`` is "srgb" (default, as the RTI tools fit) or "linear" (module docstring).
    """

    hemispherical = True

    def __init__(self, field: ReflectanceField, space: str = "srgb") -> None:
        super().__init__(field)
        _set_space(self, space)
        design = self._functions(self.directions)
        if field.n < design.shape[1]:
            raise ModelError(f"{self.name} has {design.shape[1]} coefficients and needs at least "
                             f"as many lights; this capture has {field.n}")
        self.coefficients = _least_squares(design, _in_space(field.images, self.space))

    def _functions(self, q: np.ndarray) -> np.ndarray:
        raise NotImplementedError

    def _basis(self, q: np.ndarray) -> np.ndarray:
        return self._functions(q)


class PTMModel(FittedModel):
    """Biquadratic polynomial texture map (Malzbender et al. 2001), 6 coefficients.

    ``L(lu, lv) = a0 lu^2 + a1 lv^2 + a2 lu lv + a3 lu + a4 lv + a5`` with ``(lu, lv) = (x, y)``
    of the light direction, fitted per pixel and channel by least squares.

    Parameters
    ----------
    field : ReflectanceField
        A dome capture (PTM is hemispherical).
    """

    name = "ptm"

    def _functions(self, q: np.ndarray) -> np.ndarray:
        lu, lv = q[:, 0], q[:, 1]
        return np.stack([lu * lu, lv * lv, lu * lv, lu, lv, np.ones_like(lu)], axis=-1)


class HSHModel(FittedModel):
    """Hemispherical harmonics (Gautron et al. 2004) of :func:`relume.sphere.hsh`.

    Parameters
    ----------
    field : ReflectanceField
        A dome capture (HSH is hemispherical).
    order : int, default 3
        2 (4 coefficients, ``hsh2``) or 3 (9 coefficients, ``hsh3``).
    """

    name = "hsh"

    def __init__(self, field: ReflectanceField, order: int = 3, space: str = "srgb") -> None:
        self.order = int(order)
        self.name = f"hsh{self.order}"
        super().__init__(field, space=space)

    def _functions(self, q: np.ndarray) -> np.ndarray:
        return sphere.hsh(q, self.order)


def _hsh2(field: ReflectanceField, **params) -> HSHModel:
    """HSH of order 2 (4 coefficients)."""
    return HSHModel(field, order=2, **params)


def _hsh3(field: ReflectanceField, **params) -> HSHModel:
    """HSH of order 3 (9 coefficients)."""
    return HSHModel(field, order=3, **params)


def _superres(field: ReflectanceField, **params) -> RelightingModel:
    """The superresolution field (paper sections 4-6): :class:`relume.model.SuperresModel`,
    with ``config``, ``executor`` and ``progress`` as parameters."""
    from relume.model import fit_superres

    return fit_superres(field, **params)


def _guided(field: ReflectanceField, **params) -> RelightingModel:
    """Model-guided interpolation (issue 13): :class:`relume.guided.GuidedModel`."""
    from relume.guided import GuidedModel

    return GuidedModel(field, **params)


def _mixed(field: ReflectanceField, **params) -> RelightingModel:
    """Predictors mixed by their validation on the capture (issue 13):
    :class:`relume.mixing.MixedModel`."""
    from relume.mixing import MixedModel

    return MixedModel(field, **params)


#: The classic relighting models by name (METHOD.md, "Evaluation protocol": the baselines).
MODELS = {
    "nearest": NearestModel,
    "linear": LinearModel,
    "ptm": PTMModel,
    "hsh2": _hsh2,
    "hsh3": _hsh3,
    "rbf": RBFModel,
}
#: Every relighting method :func:`fit` knows: the classic models of :data:`MODELS` (linear in
#: their coefficient images, held in memory) and the paper's superresolution field
#: (:class:`relume.model.SuperresModel`, whose dense images are synthesised on demand).
METHODS = {**MODELS, "superres": _superres, "guided": _guided, "mixed": _mixed}


def fit(field: ReflectanceField, method: str = "linear", **params) -> RelightingModel:
    """Fit a relighting model to a capture (METHOD.md, "Output and relighting").

    Parameters
    ----------
    field : ReflectanceField
    method : str, default "linear"
        One of :data:`METHODS`: nearest, linear, ptm, hsh2, hsh3, rbf, superres.
    **params
        Passed to the model (e.g. ``sigma`` for rbf, ``below_horizon`` for linear,
        ``config`` for superres: a :class:`relume.config.Config`).

    Returns
    -------
    RelightingModel

    Raises
    ------
    OptionError
        Unknown method (a ValueError).
    ModelError
        The model cannot represent this capture (PTM/HSH on a full sphere, too few lights).
    """
    try:
        make = METHODS[method]
    except KeyError:
        raise OptionError(f"--method {method!r}: unknown relighting method; known: "
                          f"{', '.join(METHODS)} (e.g. --method linear)") from None
    try:
        return make(field, **params)
    except (CaptureError, ModelError) as exc:
        raise _naming_source(exc, field.metadata.get("source")) from exc


def _naming_source(error: CaptureError | ModelError, source: str | None) -> UserError:
    """The same error with the capture it is about named, when it names no file yet (the
    triangulation and the models see directions, not files)."""
    if source is None or (isinstance(error, CaptureError) and error.path is not None):
        return error
    if isinstance(error, CaptureError):
        return CaptureError(error.problem, source, fix=error.fix)
    return ModelError(f"{source}: {error}")


# --------------------------------------------------------------------------------------------
# Light kinds
# --------------------------------------------------------------------------------------------

def render_point(model: RelightingModel, direction: np.ndarray) -> np.ndarray:
    """Image under a point (distant) light from ``direction``.

    Parameters
    ----------
    model : RelightingModel
    direction : array_like, shape (3,)

    Returns
    -------
    ndarray, shape (H, W, C), float32
    """
    return model.render(np.asarray(direction, dtype=np.float64).reshape(3))


def disc_samples(radius_deg: float, spacing_deg: float = 1.0, min_samples: int = 64,
                 max_samples: int = 40000) -> int:
    """Number of quadrature samples for a disc of angular radius ``radius_deg``.

    One sample per ``spacing_deg``-square of solid angle (the cap's solid angle
    ``2 pi (1 - cos r)`` divided by ``spacing^2``), at least ``min_samples`` and at most
    ``max_samples``: 1 degree spacing gives about 20600 samples for the hemisphere, 64 for any
    disc under ~4.5 degrees. With inputs ~2 degrees apart (a two-level subdivided dome) every
    hat function then gets several samples per triangle, and the mean converges to well under
    1 % (see the tests).

    Parameters
    ----------
    radius_deg : float
    spacing_deg : float, default 1.0
    min_samples, max_samples : int, default 64, 40000

    Returns
    -------
    int
    """
    solid = 2.0 * np.pi * (1.0 - np.cos(np.radians(radius_deg)))
    n = int(np.ceil(solid / np.radians(spacing_deg) ** 2))
    return int(np.clip(n, min_samples, max_samples))


def render_disc(model: RelightingModel, centre: np.ndarray, radius_deg: float,
                samples: int | None = None) -> np.ndarray:
    """Disc area light of constant radiance and angular radius ``radius_deg``.

    METHOD.md, "Output and relighting": the mean of point lights over the disc, i.e. the model's
    basis integrated over the spherical cap and divided by its solid angle, so a small disc
    equals the point light at its centre. The integral is a uniform solid-angle quadrature on a
    deterministic Fibonacci spiral of the cap (:func:`relume.sphere.fibonacci_cap`), where every
    sample stands for the same solid angle. Parts of the disc below the horizon of a dome
    capture contribute zero (but still count in the mean: the disc's power is fixed).

    Parameters
    ----------
    model : RelightingModel
    centre : array_like, shape (3,)
        Direction of the disc's centre.
    radius_deg : float
        Angular radius in degrees, 0 < r <= 180.
    samples : int, optional
        Quadrature points; default :func:`disc_samples` (scales with the disc's solid angle).

    Returns
    -------
    ndarray, shape (H, W, C), float32
        Scaled like a point light of the same total power.
    """
    if not 0 < radius_deg <= 180:
        raise ValueError(f"disc radius must be in (0, 180] degrees, got {radius_deg}")
    n = disc_samples(radius_deg, model.quadrature_spacing_deg) if samples is None else int(samples)
    dirs = sphere.fibonacci_cap(n, np.radians(radius_deg), centre)
    return model.render_weighted(dirs, np.full(n, 1.0 / n))


def envmap_directions(height: int, width: int, rotate_deg: float = 0.0
                      ) -> tuple[np.ndarray, np.ndarray]:
    """Directions and solid angles of the pixels of a lat-long map.

    Orientation of METHOD.md: up axis +z, row 0 at the zenith, polar angle
    ``theta = pi (v + 0.5) / H``; azimuth ``phi = 2 pi (u + 0.5) / W`` from +x towards +y. The
    map turns by ``rotate_deg`` counter-clockwise about +z: a feature at map azimuth ``phi``
    lights from world azimuth ``phi + rotate``.

    Solid angles are exact per row band, ``(2 pi / W) (cos theta_top - cos theta_bottom)`` (the
    integral of ``sin theta dtheta dphi`` over the pixel); they sum to 4 pi.

    Parameters
    ----------
    height, width : int
    rotate_deg : float, default 0

    Returns
    -------
    directions : ndarray, shape (H, W, 3)
    solid_angle : ndarray, shape (H, W)
    """
    theta = np.pi * (np.arange(height) + 0.5) / height
    phi = 2.0 * np.pi * (np.arange(width) + 0.5) / width + np.radians(rotate_deg)
    st, ct = np.sin(theta)[:, None], np.cos(theta)[:, None]
    dirs = np.stack(np.broadcast_arrays(st * np.cos(phi), st * np.sin(phi), ct), axis=-1)
    edges = np.cos(np.pi * np.arange(height + 1) / height)
    band = (edges[:-1] - edges[1:]) * 2.0 * np.pi / width
    return dirs, np.broadcast_to(band[:, None], (height, width)).copy()


def _overlap(n_in: int, n_out: int) -> np.ndarray:
    """(n_out, n_in) fraction of each input bin of [0, 1] lying in each output bin."""
    a = np.arange(n_in + 1) / n_in
    b = np.arange(n_out + 1) / n_out
    lo = np.maximum(a[None, :-1], b[:-1, None])
    hi = np.minimum(a[None, 1:], b[1:, None])
    return np.clip(hi - lo, 0.0, None) * n_in


def map_power(envmap: np.ndarray, size: tuple[int, int] | None) -> np.ndarray:
    """Power per pixel ``L dOmega`` of the map, area-summed onto a ``size`` grid (or not): what
    :func:`render_envmap` integrates, and the map the web viewer receives."""
    h, w = envmap.shape[:2]
    _, solid = envmap_directions(h, w)
    power = envmap * solid[..., None]
    if size is None or (h <= size[0] and w <= size[1]):
        return power
    ho, wo = min(h, size[0]), min(w, size[1])
    rows, cols = _overlap(h, ho), _overlap(w, wo)
    power = np.tensordot(rows, power, axes=(1, 0))  # (ho, w, c)
    return np.moveaxis(np.tensordot(cols, power, axes=(1, 1)), 0, 1)  # (ho, wo, c)


def render_envmap(model: RelightingModel, envmap: np.ndarray, rotate_deg: float = 0.0,
                  size: tuple[int, int] | None = (64, 128)) -> np.ndarray:
    """Image under a lat-long environment map (linear HDR).

    METHOD.md, "Output and relighting": ``image = sum over map pixels of L(w) basis(w) dOmega``
    times the coefficient images, with the orientation of :func:`envmap_directions`. Negative
    pixels are clamped to zero with a warning. Dome captures get nothing from the lower
    hemisphere (their basis is zero there).

    Speed: a map larger than ``size`` is first reduced to it by area summation of the power
    ``L dOmega`` (exact overlap of pixel bins, total power preserved); each reduced pixel then
    acts as a point light of its summed power from its centre. 64 x 128 (2.8 degree pixels) is
    ample for the smooth classic models; pass ``size=None`` to keep the full resolution.

    Parameters
    ----------
    model : RelightingModel
    envmap : array_like, shape (Hm, Wm) or (Hm, Wm, Cm)
        Linear radiance; ``Cm`` 1 or 3. One channel lights all channels; a single-channel
        capture under a 3-channel map gives a 3-channel image; 3 by 3 multiplies per channel.
    rotate_deg : float, default 0
        Counter-clockwise turn of the map about +z, in degrees.
    size : (int, int) or None, default (64, 128)
        Largest (rows, columns) used for the integration.

    Returns
    -------
    ndarray, shape (H, W, C'), float32
    """
    env = np.asarray(envmap, dtype=np.float64)
    if env.ndim == 2:
        env = env[..., None]
    if env.ndim != 3:
        raise ValueError(f"envmap must be (H, W) or (H, W, C), got shape {env.shape}")
    _broadcast_channels(model.shape[2], env.shape[2])
    if np.any(env < 0):
        warnings.warn(f"environment map has {int(np.sum(env < 0))} negative values; clamped "
                      "to zero", stacklevel=2)
        env = np.clip(env, 0.0, None)
    if model.space != "linear" and size is not None:
        size = (min(size[0], 32), min(size[1], 64))  # encoded models render every map pixel
    power = map_power(env, size)
    dirs, _ = envmap_directions(power.shape[0], power.shape[1], rotate_deg)
    dirs, power = dirs.reshape(-1, 3), power.reshape(-1, power.shape[2])
    keep = np.any(power > 0, axis=1)
    if model.zero_below_horizon:
        keep &= dirs[:, 2] > 0
    return model.render_weighted(dirs[keep], power[keep])


def expose(image: np.ndarray, ev: float) -> np.ndarray:
    """Exposure change by ``ev`` stops: ``image * 2 ** ev`` (dtype kept).

    Parameters
    ----------
    image : ndarray
    ev : float

    Returns
    -------
    ndarray
    """
    image = np.asarray(image)
    scale = 2.0 ** float(ev)
    return image * (image.dtype.type(scale) if image.dtype.kind == "f" else scale)
