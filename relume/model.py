"""The superresolution field as a model: fit once, render any light (paper sections 4-6).

Fitting does what every light has in common: the segmentation of section 4, the upsampled
shadow maps and highlight layers of section 5 and the trust maps (where the flow and the sharp
shadow maps are trusted). Rendering synthesises (section 6) only the images of the dense
directions a light needs and blends them linearly on the dense triangulation, so a frame equals
the written dense field relit with ``linear`` and never needs that field::

    model = relume.fit(field, "superres")               # or relight.fit(field, "superres")
    image = model.render([0.3, 0.2, 0.93])              # (H, W, C) float32, linear
    parts = model.render([0.3, 0.2, 0.93], layers=True) # Layers: hypotheses, Sbar, H, weights
    image = relight.render_envmap(model, envmap)        # disc and environment lights as usual
    model.save("icon.model")                            # relume.load_model("icon.model")

Synthesised images are kept in a bounded least-recently-used cache
(``config.execution.cache_images``); each depends only on its own direction (its random draws
are keyed by its index), so the cache never changes a result.

On disk a model is a folder: ``model.json`` (the manifest: format version, configuration,
input hashes, relume's and the method's versions, names, counts, edge reports) and
``data.zarr``, a zarr v3 store chunked by light and spatial tile (:data:`TILE` px):

=====================  ==========================  =========================================
array                  shape, dtype                chunks
=====================  ==========================  =========================================
``images``             (n, H, W, C) float32         (1, TILE, TILE, C): the measured images
``diffuse``            (n, H, W, C) float32         (1, TILE, TILE, C): their ``D``
``lit``                (m, H, ceil(W/8)) uint8      (64, TILE, TILE/8): shadow maps, rows packed
``highlight_offsets``  (m + 1,) int64               ``H_k`` is entries ``offsets[k]:[k+1]``
``highlight_indices``  (total,) int32               flat pixel indices, ascending per light
``highlight_values``   (total, C) float32           (so a tile's rows are one range)
``directions``         (m, 3) float64               the dense directions, measured first
``level``, ``parents``, ``triangle``, ``weights``   the subdivision (UpsampledMaps)
``flow_trust``         (H, W) float32               (TILE, TILE); absent when not checked
``shadow_trust``       (H, W) float32               (TILE, TILE); absent when not checked
``mixing/``            group, absent without mixing  the :class:`relume.mixing.Mixer`:
                                                    ``weight_<name>``, ``error_<name>`` (H, W);
                                                    the reflectance model's ``normals``,
                                                    ``coefficients``, ``lobes``, ``views``,
                                                    ``fit_error``, ``inliers``, ``labels``; the
                                                    photometric stereo's ``ps_normals``,
                                                    ``ps_albedo``, ``ps_confidence``
=====================  ==========================  =========================================

Nothing is pickled: the manifest is JSON and the arrays are plain numbers. A capture larger
than one spatial tile is fitted tile by tile instead (``relume fit``; ``format_version`` 3,
:mod:`relume.tiled_model`): one such group per tile, over the tile's crop, and
:func:`load_model` returns a :class:`relume.tiled_model.TiledSuperresModel`.
"""

from __future__ import annotations

import copy
import json
from collections import OrderedDict
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from relume import sphere
from relume.config import DEFAULTS, Config
from relume.errors import ModelError
from relume.executor import Executor, SerialExecutor, open_executor
from relume.field import ReflectanceField, StoredImages
from relume.relight import RelightingModel, _broadcast_channels, coefficient_images
from relume.report import mean_or_none
from relume.sphere import DROP_BELOW
from relume.workfolder import METHOD_VERSION, field_hash, file_hashes

__all__ = ["Layers", "MODEL_FORMAT", "MODEL_FORMAT_VERSION", "SuperresModel", "fit_superres",
           "load_model", "synthesise_direction"]

MODEL_FORMAT = "relume-superres-model"
#: Version of the model folder's layout; a reader refuses a newer one.
MODEL_FORMAT_VERSION = 3   # 2: the mixing group (issue 13); 3: spatial tiles (issue 14)
#: The version an untiled model folder is written with (its layout did not change in 3).
UNTILED_FORMAT_VERSION = 2
MANIFEST = "model.json"
STORE = "data.zarr"
TILE = 256
#: Misses synthesised in this process rather than on the executor (a pool costs its start).
SERIAL_MISSES = 3
#: Images synthesised per executor batch when streaming a many-light sum.
BATCH = 64


@dataclass(frozen=True)
class Layers:
    """The parts of one rendered point light (diagnostics and figures).

    Every field is a blend of the dense corners with the same barycentric weights as the image,
    so ``paper == diffuse + highlight`` (up to float32 rounding), and ``image == paper`` when
    the model mixes no other predictor in. A measured corner contributes its observed ``D`` to
    both hypotheses and its binary shadow map to ``sbar``.

    Attributes
    ----------
    image : (H, W, C) float32, what :meth:`SuperresModel.render` returns.
    paper : (H, W, C) float32, the paper's image alone (before the mixing of issue 13).
    diffuse : (H, W, C) float32, the diffuse part (``R_reco``, regularised with priors).
    highlight : (H, W, C) float32, the upsampled highlight layers ``H``.
    lit, shadowed : (H, W, C) float32, the hypotheses ``R_lit`` and ``R_shadowed`` (paper 6.1).
    sbar : (H, W) float32, ``Sbar``: the per-pixel weight of ``R_lit`` against ``R_shadowed``.
    shadow_trust : (H, W) float32 or None, weight of the sharp shadow maps in ``Sbar``.
    flow_trust : (H, W) float32 or None, weight of the flow in the highlight layers.
    corners : (k,) int, the dense directions blended; ``weights`` (k,) their weights.
    mixing_weights : name -> (H, W) weight of each predictor (:class:`relume.mixing.Mixer`),
        None without mixing.
    """

    image: np.ndarray
    diffuse: np.ndarray
    highlight: np.ndarray
    lit: np.ndarray
    shadowed: np.ndarray
    sbar: np.ndarray
    shadow_trust: np.ndarray | None
    flow_trust: np.ndarray | None
    corners: np.ndarray
    weights: np.ndarray
    paper: np.ndarray | None = None
    mixing_weights: dict | None = None


def synthesise_direction(index: int, inputs: dict):
    """Synthesise dense direction ``index`` (paper section 6; a task of the executor).

    ``inputs`` is :meth:`SuperresModel.synthesis_inputs` (its optional
    ``regularise_options``: extra arguments of :func:`relume.priors.regularise`, such as a
    spatial tile's ``origin``). Returns the image (H, W, C) float32
    and the shares of its pixels extrapolated and regularised."""
    from relume.synthesis import synthesise

    s = inputs
    image, stats = synthesise(index, s["maps"], s["diffuse"], s["sbar"], config=s["config"],
                              regularise_options=s.get("regularise_options"))
    return mixed(image, index, s), (stats.extrapolated_share, stats.regularised_share)


def mixed(image: np.ndarray, index: int, inputs: dict) -> np.ndarray:
    """The paper's image of dense direction ``index`` mixed with the other predictors by their
    validation on the capture (:class:`relume.mixing.Mixer`; unchanged without a mixer)."""
    mixer = inputs.get("mixer")
    if mixer is None:
        return image
    return mixer.mix(image[None], inputs["maps"].directions[index][None])[0]


class SuperresModel(RelightingModel):
    """The upsampled reflectance field as a relighting model (paper sections 4-6).

    Estimator style: ``SuperresModel(config).fit(field)`` prepares once;
    :meth:`render` then works at any direction. The coefficient images of the base class are
    the images of the dense directions (measured ones first), synthesised on demand, and the
    basis is linear blending on the dense triangulation.

    Parameters
    ----------
    config : relume.config.Config, optional
        The method's parameters (the paper's defaults); ``execution.cache_images`` bounds the
        cache of synthesised images.
    executor : relume.executor.Executor, optional
        Runs fitting and the synthesis of many images at once (default one made from
        ``config.execution`` for each such call; the caller closes one passed in).
    """

    name = "superres"
    space = "linear"
    quadrature_spacing_deg = 1.0

    def __init__(self, config: Config | None = None, executor: Executor | None = None) -> None:
        self.config = config or DEFAULTS
        self.executor = executor
        self.maps = None
        #: The image position (row, column) of the model's first pixel when it models one
        #: spatial tile's crop (:mod:`relume.tiled_model`): the priors' random draws are keyed
        #: by it. None for a whole image.
        self.origin: tuple[int, int] | None = None
        self._cache: OrderedDict[int, np.ndarray] = OrderedDict()
        self._sbar_measured: np.ndarray | None = None
        self.shares: dict[int, tuple[float, float]] = {}

    # --- fitting ---------------------------------------------------------------------------

    def fit(self, field: ReflectanceField, progress: bool = False,
            guided=None) -> "SuperresModel":
        """Segment ``field`` (section 4), upsample its maps and compute the trust maps
        (section 5, :func:`relume.upsampling.upsample_segmentation`), then the mixer of
        issue 13 (``guided``: an already fitted :class:`relume.guided.GuidedModel` of
        ``field`` under this configuration). Returns ``self``."""
        from relume.upsampling import upsample_segmentation
        from relume.segmentation import segment_field

        with open_executor(self.executor, self.config.execution) as executor:
            seg = segment_field(field, self.config, progress=progress, executor=executor)
            maps = upsample_segmentation(field, seg, self.config, executor=executor,
                                         progress=progress, release_highlights=True)
        return self.set_fitted(field, seg.diffuse, maps,
                               mixer=fit_superres_mixer(field, self.config, guided))

    def set_fitted(self, field: ReflectanceField, diffuse: np.ndarray, maps,
                   inputs: dict | None = None, mixer=None) -> "SuperresModel":
        """Take the fitted state from its parts: the measured ``field``, its ``D``, the
        upsampled maps of that field under ``self.config`` and the
        :class:`relume.mixing.Mixer` (None: the paper's images alone). Returns ``self``."""
        self.mixer = mixer

        self.images = coefficient_images(field.images)   # a lazy array stays on disk
        self.diffuse = diffuse if isinstance(diffuse, StoredImages) else \
            np.asarray(diffuse, dtype=np.float32)   # a stored stack is read as renders need it
        self.maps = maps
        self.names = list(field.names)
        self.measured_directions = np.asarray(field.directions, dtype=np.float64)
        self.full_sphere = bool(field.full_sphere)
        self.zero_below_horizon = not self.full_sphere
        self.inputs = inputs or {"source": str(field.metadata.get("source", "")),
                                 "hash": field_hash(field), "files": file_hashes(field)}
        self.directions = sphere.normalize(maps.directions)
        self.triangulation = sphere.triangulate(maps.directions, self.full_sphere)
        self._sbar_measured = None
        self._cache.clear()
        self.shares.clear()
        return self

    def with_config(self, config: Config, guided=None) -> "SuperresModel":
        """The same fitted state under another configuration that shares it: only the
        ``priors``, ``mixing``, ``reflectance``, ``output`` and ``execution`` sections may
        differ (the
        segmentation and the maps do not depend on them; the mixer is refitted when the
        ``mixing`` or ``reflectance`` section differs). The cache starts empty."""
        if _fit_settings(config) != _fit_settings(self.config):
            raise ModelError("this model was fitted with other settings than the new "
                             "configuration's (only its priors, mixing, output and execution "
                             "sections may differ); fit a new model")
        other = SuperresModel(config, self.executor)
        other.origin = self.origin
        same_mixer = _mixer_settings(config) == _mixer_settings(self.config)
        mixer = self.mixer if same_mixer else fit_superres_mixer(self.measured_field(), config,
                                                                 guided)
        other.set_fitted(self.measured_field(), self.diffuse, self.maps, self.inputs,
                         mixer=mixer)
        return other

    def measured_field(self) -> ReflectanceField:
        """The measured capture the model was fitted to (its images, directions and names)."""
        return measured_field_of(self)

    @property
    def sbar_measured(self) -> np.ndarray:
        """(n, H, W) float32, the measured directions' blurred shadow maps ``Sbar`` (paper
        6.1), computed on the first synthesis (a frame at a measured light needs none); for a
        model whose ``D`` is read on demand (a stored tile), a
        :class:`relume.blurred_shadows.MeasuredBlurredShadows` that makes each map when it
        is first used."""
        if self._sbar_measured is None:
            if isinstance(self.diffuse, StoredImages):
                from relume.blurred_shadows import MeasuredBlurredShadows

                self._sbar_measured = MeasuredBlurredShadows(
                    self.maps, neighbours=self.config.synthesis.shadow_blur_neighbours)
            else:
                self._sbar_measured = _measured_sbar(self.maps, self.config)
        return self._sbar_measured

    @property
    def pixelwise(self) -> bool:
        """Whether each pixel of a synthesised image depends on that pixel's fitted state
        alone: paper section 6 without the priors of 6.2 (their patch windows reach around
        the pixel) and without the mixer of issue 13 (its predictors are fitted over the
        model's pixels). Then :meth:`window` gives the same numbers over fewer pixels."""
        return not self.config.priors.enabled and self.mixer is None

    def window(self, rows: slice, cols: slice) -> "SuperresModel":
        """The model of the pixels ``[rows, cols]`` alone (slices with explicit bounds): it
        synthesises and renders there the same numbers as this model, in the time of the
        window's pixels -- a spatial tile's core without its halo (:mod:`relume.tiling`), or
        with steps every s-th pixel (the pixels an export's PCA is computed from,
        :mod:`relume.export.tiles`; its ``origin`` is then its first pixel's). Needs a
        :attr:`pixelwise` model; its cache starts empty."""
        self._fitted()
        if not self.pixelwise:
            raise ModelError("a window of a superres model needs one that synthesises every "
                             "pixel from its own state (no priors, no mixer)")
        other = copy.copy(self)
        other.images = _window_of(self.images, rows, cols)
        other.diffuse = _window_of(self.diffuse, rows, cols, contiguous=True)
        other.maps = self.maps.window(rows, cols)
        top, left = self.origin or (0, 0)
        other.origin = (top + rows.start, left + cols.start)
        other._sbar_measured = None
        other._cache = OrderedDict()
        other.shares = {}
        return other

    def _fitted(self) -> None:
        if self.maps is None:
            raise ModelError("the superres model is not fitted: call fit(field) or load_model")

    # --- the base class's interface --------------------------------------------------------

    @property
    def n_measured(self) -> int:
        """Number of measured directions (the first of :attr:`directions`)."""
        return len(self.images)

    @property
    def k(self) -> int:
        """Number of dense directions (the coefficient images)."""
        return len(self.maps.directions)

    @property
    def shape(self) -> tuple[int, int, int]:
        return tuple(self.maps.image_shape)  # type: ignore[return-value]

    @property
    def cache_size(self) -> int:
        """Most synthesised images held (``config.execution.cache_images``)."""
        return int(self.config.execution.cache_images)

    def _basis(self, q: np.ndarray):
        return sphere.weight_matrix(self.triangulation, q)

    def render(self, direction: np.ndarray, layers: bool = False):
        """Image under a point light from ``direction`` (METHOD.md "Output and relighting").

        The barycentric blend of the images of the dense triangle containing the direction,
        synthesised on demand (paper section 6) and cached.

        Parameters
        ----------
        direction : array_like, shape (3,) or (q, 3)
        layers : bool, default False
            Return the :class:`Layers` of one direction instead of the image.

        Returns
        -------
        ndarray, shape (H, W, C) (or (q, H, W, C)), float32, linear; or Layers
        """
        self._fitted()
        d = np.asarray(direction, dtype=np.float64)
        queries = sphere.normalize(np.atleast_2d(d))
        if layers:
            if len(queries) != 1:
                raise ValueError("layers=True renders one direction at a time")
            return self._layers(queries[0])
        corners, weights = sphere.barycentric_weights(self.triangulation, queries)
        images = self.dense_images(_weighted_corners(corners, weights))
        out = np.stack([self._blend(images, c, w) for c, w in zip(corners, weights)])
        if self.mixer is not None and self.config.mixing.query_direction \
                and "guided" in self.mixer.models:
            out = self._guided_at_queries(out, queries, corners, weights)
        return out[0] if d.ndim == 1 else out

    def _guided_at_queries(self, out, queries, corners, weights) -> np.ndarray:
        """``mixing.query_direction``: the guided part of the blend of the dense corners
        replaced by the guided prediction at the query itself (equal at dense directions)."""
        guided = self.mixer.models["guided"]
        share = self.mixer.weights["guided"][:, :, None]
        for row, (c, w) in enumerate(zip(corners, weights)):
            keep = w > DROP_BELOW
            if not keep.any():
                continue
            at_corners = guided.render(self.directions[c[keep]])
            blended = np.tensordot(w[keep].astype(np.float32), at_corners, axes=(0, 0))
            out[row] += share * (guided.render(queries[row]) - blended)
        return out

    def apply(self, coefficient_weights: np.ndarray) -> np.ndarray:
        """Image from weights of the dense images (the base class's disc and environment
        lights end here): the weighted sum streamed over the images with weight, the misses
        synthesised on the executor, so at most :attr:`cache_size` images are held."""
        self._fitted()
        w = np.asarray(coefficient_weights, dtype=np.float64)
        w = w.reshape(len(w), -1)
        channels = self.shape[2] if w.shape[1] == 1 else _broadcast_channels(self.shape[2],
                                                                              w.shape[1])
        out = np.zeros(self.shape[:2] + (channels,), dtype=np.float64)
        active = np.flatnonzero(np.any(w != 0, axis=1))
        for k, image in self.iter_dense_images(active):
            for c in range(channels):
                out[..., c] += w[k, min(c, w.shape[1] - 1)] * image[..., min(c, self.shape[2] - 1)]
        return out.astype(np.float32)

    # --- the dense images ------------------------------------------------------------------

    def synthesis_inputs(self) -> dict:
        """The read-only inputs of :func:`synthesise_direction`."""
        inputs = synthesis_inputs(self.maps, self.diffuse, self.config, self.mixer,
                                  self.sbar_measured)
        if self.origin is not None:
            inputs["regularise_options"] = {"origin": tuple(self.origin)}
        return inputs

    def cached(self) -> list[int]:
        """Dense directions whose images the cache holds, least recently used first."""
        return list(self._cache)

    def dense_images(self, indices) -> dict[int, np.ndarray]:
        """The images of dense directions ``indices`` (measured or synthesised), by index."""
        return dict(self.iter_dense_images(indices))

    def iter_dense_images(self, indices):
        """Yield ``(index, image)`` for dense directions ``indices`` in their order; misses
        are synthesised (more than :data:`SERIAL_MISSES` of them on the executor, in
        batches) and kept in the cache. Images are read-only."""
        indices = list(dict.fromkeys(int(k) for k in indices))
        hits = {k: self._cache[k] for k in indices if k in self._cache}
        misses = [k for k in indices if k >= self.n_measured and k not in hits]
        made: dict[int, np.ndarray] = {}
        batches = iter([misses[i:i + BATCH] for i in range(0, len(misses), BATCH)])
        pending = set(misses)
        with self._executor_for(len(misses)) as executor:
            for k in indices:
                if k < self.n_measured:
                    yield k, self.images[k]
                    continue
                if k in pending and k not in made:
                    made = self._synthesise(next(batches), executor)
                image = made.get(k)
                if image is None:
                    image = hits[k]
                    if k in self._cache:
                        self._cache.move_to_end(k)
                yield k, image

    def _synthesise(self, batch: list[int], executor: Executor) -> dict[int, np.ndarray]:
        results = executor.map(synthesise_direction, batch, self.synthesis_inputs())
        made = {}
        for k, (image, shares) in zip(batch, results):
            image.setflags(write=False)
            made[k] = image
            self.shares[k] = shares
            self._remember(k, image)
        return made

    def _remember(self, k: int, image: np.ndarray) -> None:
        if self.cache_size <= 0:
            return
        self._cache[k] = image
        self._cache.move_to_end(k)
        while len(self._cache) > self.cache_size:
            self._cache.popitem(last=False)

    def _executor_for(self, misses: int):
        if misses <= SERIAL_MISSES:
            return SerialExecutor()
        return open_executor(self.executor, self.config.execution)

    def _blend(self, images: dict, corners: np.ndarray, weights: np.ndarray) -> np.ndarray:
        from relume.reconstruction import interpolate

        if not np.any(weights > DROP_BELOW):      # below a dome's horizon: no information
            return np.zeros(self.shape, np.float32)
        return interpolate(images, corners, weights)

    def _layers(self, query: np.ndarray) -> Layers:
        from relume.synthesis import synthesise_parts

        corners, weights = sphere.barycentric_weights(self.triangulation, query[None])
        corners, weights = corners[0], weights[0]
        keep = weights > DROP_BELOW
        corners, weights = corners[keep], weights[keep]
        parts = {}
        for k in (int(c) for c in corners):
            if k < self.n_measured:
                d = self.diffuse[k]
                parts[k] = dict(image=self.images[k], paper=self.images[k], diffuse=d,
                                highlight=self.maps.highlight[k],
                                lit=d, shadowed=d, sbar=self.maps.lit(k).astype(np.float32))
                continue
            p = synthesise_parts(k, self.maps, self.diffuse, self.sbar_measured,
                                 config=self.config)
            parts[k] = dict(image=mixed(p.image, k, self.synthesis_inputs()), paper=p.image,
                            diffuse=p.diffuse, highlight=p.highlight,
                            lit=p.reconstruction.lit_part, shadowed=p.reconstruction.shadow_part,
                            sbar=p.sbar[..., None])
        for k in parts:
            parts[k]["sbar"] = np.asarray(parts[k]["sbar"]).reshape(self.shape[:2] + (1,))

        def blend(name):
            if not len(corners):
                channels = 1 if name == "sbar" else self.shape[2]
                return np.zeros(self.shape[:2] + (channels,), np.float32)
            return self._blend({k: v[name] for k, v in parts.items()}, corners, weights)

        return Layers(image=blend("image"), diffuse=blend("diffuse"),
                      highlight=blend("highlight"), lit=blend("lit"), shadowed=blend("shadowed"),
                      sbar=blend("sbar")[..., 0], shadow_trust=self.maps.shadow_trust,
                      flow_trust=self.maps.flow_trust, corners=corners, weights=weights,
                      paper=blend("paper"),
                      mixing_weights=None if self.mixer is None else dict(self.mixer.weights))

    # --- the bench's facts -----------------------------------------------------------------

    def predict(self, directions: np.ndarray) -> tuple[np.ndarray, dict]:
        """Images at ``directions`` and the facts the bench reports: shares of pixels
        extrapolated and regularised over the synthesised images used, counts, trust."""
        directions = np.atleast_2d(np.asarray(directions, dtype=np.float64))
        images = self.render(directions)
        corners, weights = sphere.barycentric_weights(self.triangulation, directions)
        used = [k for k in _weighted_corners(corners, weights) if k >= self.n_measured]
        shares = np.asarray([self.shares[k] for k in used if k in self.shares] or [(0.0, 0.0)])
        info = {"extrapolated_share": float(shares[:, 0].mean()),
                "regularised_share": float(shares[:, 1].mean()),
                "synthesised_images": len(used), "dense_directions": self.k,
                "edge_reports": len(self.maps.reports),
                "flow_trust": mean_or_none(self.maps.flow_trust),
                "shadow_trust": mean_or_none(self.maps.shadow_trust)}
        return images, info

    # --- on disk ---------------------------------------------------------------------------

    def save(self, path: str | Path, overwrite: bool = False) -> Path:
        """Write the model folder (module docstring), atomically. Returns the path."""
        from relume.capture import atomic_directory
        from relume.outputs import check_output

        self._fitted()
        path = check_output(path, overwrite)
        with atomic_directory(path) as tmp:
            root = _create_root(tmp / STORE, UNTILED_FORMAT_VERSION)
            write_state(self, root, images=True)
            (tmp / MANIFEST).write_text(json.dumps(self.manifest(), indent=1, sort_keys=True)
                                        + "\n")
        return path

    def manifest(self) -> dict:
        """The content of ``model.json``."""
        from relume import __version__

        return {
            "format": MODEL_FORMAT, "format_version": UNTILED_FORMAT_VERSION,
            "relume_version": __version__, "method_version": METHOD_VERSION,
            "config": self.config.method_dict(), "input": self.inputs,
            "names": self.names, "full_sphere": self.full_sphere,
            "shape": list(self.shape), "tile": TILE,
            "counts": {"measured": self.n_measured, "dense": self.k},
            **self.state_facts(),
        }

    def state_facts(self) -> dict:
        """What the manifest says of the fitted state besides its arrays: the mixer's
        predictors and the edge reports (a tile of a tiled model keeps them in its group's
        attributes)."""
        return {"mixing": None if self.mixer is None else {
                    "predictors": list(self.mixer.weights),
                    "field_of_view_deg": _guided_field_of_view(self.mixer)},
                "edge_reports": [r.as_json() for r in self.maps.reports]}

    def __repr__(self) -> str:
        if self.maps is None:
            return "<SuperresModel superres: not fitted>"
        return (f"<SuperresModel superres: {self.n_measured} measured + "
                f"{self.k - self.n_measured} synthesised directions of {self.shape}, "
                f"{len(self._cache)}/{self.cache_size} cached>")


def measured_field_of(model) -> ReflectanceField:
    """The measured capture of a fitted model (untiled or tiled): its ``images``,
    ``measured_directions`` and ``names``, and in the metadata its source, the source files'
    hashes and whether it covers the full sphere."""
    return ReflectanceField(model.images, model.measured_directions, model.names,
                            metadata={"source": model.inputs.get("source", ""),
                                      "file_hashes": dict(model.inputs.get("files", {})),
                                      "full_sphere": model.full_sphere})


def fit_superres(field: ReflectanceField, config: Config | None = None,
                 executor: Executor | None = None, progress: bool = False,
                 guided=None) -> SuperresModel:
    """``SuperresModel(config, executor).fit(field)`` (what ``relight.fit(field, "superres",
    config=...)`` calls)."""
    return SuperresModel(config, executor).fit(field, progress=progress, guided=guided)


# ---------------------------------------------------------------------------------------------
# Helpers
# ---------------------------------------------------------------------------------------------

def fit_superres_mixer(field: ReflectanceField, config: Config, guided=None):
    """The :class:`relume.mixing.Mixer` of a superres fit (issue 13): the paper's image in the
    base slot, the other predictors of ``config.mixing`` (``guided``: an already fitted
    :class:`relume.guided.GuidedModel`); None when ``mixing.superres`` is false (the paper's
    method alone)."""
    if not config.mixing.superres:
        return None
    from relume.mixing import fit_mixer

    return fit_mixer(field, config, guided=guided)


def _window_of(stack, rows: slice, cols: slice, contiguous: bool = False):
    """Pixels ``[rows, cols]`` of an (n, H, W, C) stack: a view of an array (a ``contiguous``
    copy for the SH fit, which reads the stack flat), or still read as needed for a
    :class:`relume.field.StoredImages`."""
    if isinstance(stack, StoredImages):
        return stack.window(rows, cols)
    window = stack[:, rows, cols]
    return np.ascontiguousarray(window) if contiguous else window


def _weighted_corners(corners: np.ndarray, weights: np.ndarray) -> list[int]:
    """The distinct corners with weight, ascending."""
    return sorted(set(int(k) for k in corners[weights > DROP_BELOW].ravel()))


def _mixer_settings(config: Config) -> str:
    """The settings the mixer depends on (``mixing.query_direction`` only changes renders)."""
    values = config.method_dict()
    mixing = {k: v for k, v in values["mixing"].items() if k != "query_direction"}
    return json.dumps([mixing] + [values[k] for k in ("reflectance", "normals", "seed")],
                      sort_keys=True)


def _fit_settings(config: Config) -> str:
    """The settings the segmentation and maps depend on: all but priors, the mixer's own
    sections, output and execution (``normals`` stays: shading labels read it)."""
    return json.dumps({k: v for k, v in config.method_dict().items()
                       if k not in ("priors", "output", "mixing", "reflectance")},
                      sort_keys=True)


def fit_key(field: ReflectanceField, config: Config) -> tuple[str, str]:
    """Two fits with the same key give the same model up to :meth:`SuperresModel.with_config`
    (the bench fits once for superres and superres-nopriors)."""
    return field_hash(field), _fit_settings(config)


def synthesis_inputs(maps, diffuse: np.ndarray, config: Config, mixer=None,
                     sbar: np.ndarray | None = None) -> dict:
    """The read-only inputs of :func:`synthesise_direction` for upsampled ``maps``, the
    measured ``diffuse`` images and the :class:`relume.mixing.Mixer` (None: the paper's images
    alone); ``sbar``, the measured directions' blurred shadow maps, is computed when not
    given."""
    return dict(maps=maps, diffuse=diffuse, config=config, mixer=mixer,
                sbar=_measured_sbar(maps, config) if sbar is None else sbar)


def _measured_sbar(maps, config: Config) -> np.ndarray:
    from relume.blurred_shadows import measured_blurred_shadows

    return measured_blurred_shadows(maps, neighbours=config.synthesis.shadow_blur_neighbours)


# ---------------------------------------------------------------------------------------------
# The store
# ---------------------------------------------------------------------------------------------

def _image_chunks(shape, side: int = TILE) -> tuple:
    return (1, min(side, shape[1]), min(side, shape[2]), shape[3])


def _create_root(path: Path, version: int):
    """The model's zarr store, empty but for its format attributes."""
    import zarr

    root = zarr.open_group(str(path), mode="w")
    root.attrs.update({"format": MODEL_FORMAT, "format_version": version})
    return root


def create_image_array(group, name: str, shape, side: int = TILE) -> "zarr.Array":
    """An (n, H, W, C) float32 array of a model store, one chunk per image and
    ``side``-pixel tile."""
    return group.create_array(name, shape=tuple(shape), dtype="float32",
                              chunks=_image_chunks(shape, side))


#: Shadow maps per chunk of the stored ``lit`` array. They are always read all together, and
#: zarr's cost per chunk read (about 1.4 ms) made one chunk per map the largest part of
#: reading a tile: 0.32 s of about 0.5 s for the 224 maps of a 640 x 640 px tile, 0.02-0.05
#: s in chunks of 64. Models written with one map per chunk read as before.
LIT_MAPS_PER_CHUNK = 64


def write_state(model: SuperresModel, root, images: bool = True, side: int = TILE) -> None:
    """Write the fitted state of ``model`` into the zarr group ``root`` (the arrays of the
    module docstring; ``images=False`` leaves out the measured images, which a tiled model
    keeps once for the whole image), its images and maps in chunks of ``side`` pixels (a
    tiled model's tile, always read whole, takes one chunk per image: zarr's cost per chunk
    read is then paid once per image, not per 256-pixel square)."""
    maps = model.maps
    h, w, c = model.shape
    stacks = (("images", model.images),) if images else ()
    for name, stack in stacks + (("diffuse", model.diffuse),):
        array = create_image_array(root, name, stack.shape, side)
        for i in range(len(stack)):
            array[i] = stack[i]
    width = (w + 7) // 8
    lit = root.create_array("lit", shape=(model.k, h, width), dtype="uint8",
                            chunks=(min(LIT_MAPS_PER_CHUNK, model.k), min(side, h),
                                    min(max(side // 8, 1), width)))
    for start in range(0, model.k, LIT_MAPS_PER_CHUNK):   # a chunk's maps unpacked at a time
        block = maps.lit_all(np.arange(start, min(start + LIT_MAPS_PER_CHUNK, model.k)))
        lit[start:start + len(block)] = np.packbits(block, axis=2)
    layers = maps.highlight
    offsets = np.cumsum([0] + [len(i) for i in layers.indices]).astype(np.int64)
    indices = np.concatenate(layers.indices).astype(np.int32) if layers.indices else \
        np.zeros(0, np.int32)
    values = np.concatenate(layers.values).astype(np.float32) if layers.values else \
        np.zeros((0, c), np.float32)
    root.create_array("highlight_offsets", data=offsets)
    root.create_array("highlight_indices", data=indices,
                      chunks=(max(1, min(1 << 18, len(indices))),))
    root.create_array("highlight_values", data=values,
                      chunks=(max(1, min(1 << 18, len(values))), c))
    for name in ("directions", "level", "parents", "triangle", "weights"):
        root.create_array(name, data=np.asarray(getattr(maps, name)))
    for name in ("flow_trust", "shadow_trust"):
        image = getattr(maps, name)
        if image is not None:
            root.create_array(name, data=np.asarray(image, np.float32),
                              chunks=(min(side, h), min(side, w)))
    if model.mixer is not None:
        group = root.create_group("mixing")
        for name, array in _mixer_arrays(model.mixer).items():
            group.create_array(name, data=np.ascontiguousarray(array))


def _mixer_arrays(mixer) -> dict[str, np.ndarray]:
    """What a model folder stores of its mixer (the module docstring's ``mixing/`` group)."""
    arrays = dict(mixer.arrays())
    arrays.update({f"error_{k}": v for k, v in mixer.errors.items()})
    guided = mixer.models.get("guided")
    if guided is not None:
        stored = guided.reflectance.arrays()
        stored["fit_error"] = stored.pop("error")
        arrays.update(stored)
        if guided.photometric is not None:
            arrays.update(ps_normals=guided.photometric.normals,
                          ps_albedo=guided.photometric.albedo,
                          ps_confidence=guided.photometric.confidence)
    return arrays


def _guided_field_of_view(mixer) -> float | None:
    guided = mixer.models.get("guided")
    return None if guided is None else float(guided.reflectance.field_of_view_deg)


def _read_mixer(path: Path, manifest: dict, measured: ReflectanceField, config: Config):
    """The :class:`relume.mixing.Mixer` of a model store ``path`` (a zarr group's folder;
    None when the manifest, or a tile's facts, name none)."""
    facts = manifest.get("mixing")
    if facts is None:
        return None
    import zarr

    from relume.guided import GuidedModel
    from relume.mixing import Mixer
    from relume.reflectance import ReflectanceModel
    from relume.relight import RBFModel

    try:
        group = zarr.open_group(str(path), mode="r")["mixing"]
        arrays = {name: np.asarray(array[...]) for name, array in group.arrays()}
        predictors = list(facts["predictors"])
        weights = {k: arrays[f"weight_{k}"] for k in predictors}
        errors = {k: arrays[f"error_{k}"] for k in predictors}
        models = {}
        if "guided" in predictors:
            reflectance = ReflectanceModel(
                normals=arrays["normals"], coefficients=arrays["coefficients"],
                lobes=arrays["lobes"], views=arrays["views"],
                field_of_view_deg=float(facts["field_of_view_deg"]),
                error=arrays["fit_error"], inliers=arrays["inliers"], labels=arrays["labels"],
                ceiling=arrays.get("ceiling"))
            models["guided"] = GuidedModel(measured, config, reflectance=reflectance)
        if "rbf" in predictors:
            models["rbf"] = RBFModel(measured)
    except Exception as error:  # zarr and a damaged manifest raise many kinds
        raise ModelError(f"{path}: cannot read the model's mixing arrays "
                         f"({type(error).__name__}: {error}); refit the model with "
                         "'relume fit'") from None
    return Mixer(models=models, weights=weights, errors=errors)


def load_model(path: str | Path, executor: Executor | None = None,
               cache_images: int | None = None) -> SuperresModel:
    """Read a model folder written by :meth:`SuperresModel.save` (or ``relume fit``).

    Parameters
    ----------
    path : the model folder.
    executor : runs the synthesis of many images at once (see :class:`SuperresModel`).
    cache_images : overrides ``execution.cache_images`` (the manifest holds no execution
        settings: they never change a result).

    Raises
    ------
    ModelError
        Not a model folder, a newer format version or another method version.
    CaptureError
        A stored name that is not a plain relative file name
        (:func:`relume.capture.validate_names`).
    """
    path = Path(path)
    manifest = read_manifest(path)
    config = _manifest_config(manifest, path)
    if cache_images is not None:
        config = config.with_overrides({"execution.cache_images": int(cache_images)})
    if manifest.get("tiling") is not None:
        from relume.tiled_model import TiledSuperresModel

        return TiledSuperresModel(path, manifest, config, executor)
    maps, images, diffuse = read_state(path / STORE, manifest)
    metadata = {"source": manifest["input"].get("source", ""),
                "full_sphere": bool(manifest["full_sphere"])}
    measured = ReflectanceField(images, maps.directions[:len(images)], manifest["names"],
                                metadata=metadata)
    mixer = _read_mixer(path / STORE, manifest, measured, config)
    return SuperresModel(config, executor).set_fitted(measured, diffuse, maps,
                                                      dict(manifest["input"]), mixer=mixer)


def is_model(path: str | Path) -> bool:
    """Whether ``path`` is a model folder (it holds ``model.json``)."""
    return (Path(path) / MANIFEST).is_file()


def read_manifest(path: Path) -> dict:
    """``model.json`` of a model folder, checked (:func:`load_model`)."""
    file = path / MANIFEST
    try:
        manifest = json.loads(file.read_text(encoding="utf-8"))
    except FileNotFoundError:
        raise ModelError(f"{path}: not a relume model (no {MANIFEST}); make one with "
                         f"'relume fit CAPTURE -o {path}'") from None
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as error:
        raise ModelError(f"{file}: cannot read the model manifest ({error}); refit the model "
                         "with 'relume fit'") from None
    if not isinstance(manifest, dict) or manifest.get("format") != MODEL_FORMAT:
        raise ModelError(f"{file}: not a relume model manifest (format is "
                         f"{manifest.get('format') if isinstance(manifest, dict) else None!r}, "
                         f"expected {MODEL_FORMAT!r})")
    version = manifest.get("format_version")
    if not isinstance(version, int) or isinstance(version, bool) or version < 1:
        raise ModelError(f"{file}: format_version {version!r} is not a version number; refit "
                         "the model with 'relume fit'")
    if version > MODEL_FORMAT_VERSION:
        raise ModelError(f"{file}: format_version {version} was written by a newer relume "
                         f"(this one reads up to {MODEL_FORMAT_VERSION}); upgrade relume or "
                         "refit the model with this one")
    if manifest.get("method_version") != METHOD_VERSION:
        raise ModelError(f"{file}: method_version {manifest.get('method_version')!r} differs "
                         f"from this relume's {METHOD_VERSION}, whose results differ; refit the "
                         "model with 'relume fit'")
    _check_manifest_fields(manifest, file)
    return manifest


def _check_manifest_fields(manifest: dict, file: Path) -> None:
    from relume.capture import validate_names

    names = manifest.get("names")
    counts = manifest.get("counts")
    if not isinstance(names, list) or not isinstance(counts, dict) \
            or counts.get("measured") != len(names):
        raise ModelError(f"{file}: 'names' must list one name per measured image "
                         f"(counts.measured); refit the model with 'relume fit'")
    validate_names(names, file, what="stored name")
    if not isinstance(manifest.get("input"), dict) or not isinstance(manifest.get("config"), dict):
        raise ModelError(f"{file}: 'input' and 'config' must be JSON objects; refit the model")


def _manifest_config(manifest: dict, path: Path) -> Config:
    from relume.errors import ConfigError

    try:
        return Config.from_dict(manifest["config"])
    except ConfigError as error:
        raise ModelError(f"{path / MANIFEST}: config: {error}") from None


def _unpack_rows(lit: np.ndarray, h: int, w: int) -> np.ndarray:
    """Shadow maps stored with their rows packed (k, h, ceil(w/8)) as UpsampledMaps holds
    them, packed over the flat image (k, ceil(h w / 8)); the same bytes when ``w % 8 == 0``."""
    if w % 8 == 0:
        return np.ascontiguousarray(lit).reshape(len(lit), h * w // 8)
    return np.concatenate([
        np.packbits(np.unpackbits(lit[s:s + 256], axis=2, count=w).reshape(-1, h * w), axis=1)
        for s in range(0, len(lit), 256)])


def read_state(path: Path, manifest: dict, images=None, lazy: bool = False):
    """``(maps, images, diffuse)`` of the fitted state in the zarr group at ``path``
    (:func:`write_state`); ``manifest`` (or a tile's facts) gives its ``shape`` and edge
    reports; ``images``, when given, stands for a group written without them. ``lazy``: the
    image stacks are :class:`StoredImages`, read as a render needs them."""
    import zarr

    from relume.upsampling import EdgeReport, SparseLayers, UpsampledMaps

    stacks = ("images", "diffuse") if lazy else ()
    try:
        root = zarr.open_group(str(path), mode="r")
        arrays = {name: StoredImages(array) if name in stacks else np.asarray(array[...])
                  for name, array in root.arrays()}      # (each array's metadata read once)
    except Exception as error:  # zarr raises many kinds for a missing or broken store
        raise ModelError(f"{path}: cannot read the model's arrays ({type(error).__name__}: "
                         f"{error}); refit the model with 'relume fit'") from None
    if images is not None:
        arrays["images"] = images
    shape = tuple(int(v) for v in manifest["shape"])
    h, w, _ = shape
    packed = _unpack_rows(arrays["lit"], h, w)
    offsets = arrays["highlight_offsets"]
    indices, values = arrays["highlight_indices"], arrays["highlight_values"]
    layers = SparseLayers(shape, [indices[a:b] for a, b in zip(offsets[:-1], offsets[1:])],
                          [values[a:b] for a, b in zip(offsets[:-1], offsets[1:])])
    reports = [EdgeReport.from_json(r) for r in manifest.get("edge_reports", [])]
    maps = UpsampledMaps(arrays["directions"], arrays["level"], arrays["parents"], packed,
                         layers, shape, arrays["triangle"], arrays["weights"], reports,
                         arrays.get("flow_trust"), arrays.get("shadow_trust"))
    return maps, arrays["images"], arrays["diffuse"]
