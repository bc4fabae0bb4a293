"""``DriftGP``: the learned drift ``f_i`` of one unknown subsystem, with save/load.

A :class:`DriftGP` holds the training data, the hyperparameters, the GPyTorch model
(:class:`~isps_torch.gp.model.BatchedExactGP`), the :class:`~isps_torch.gp.results.FitResult` and the exported
:class:`~isps_torch.gp.posterior.ExactPosterior` (``.posterior``) that the controller and the bounds use.
What it shares with the multitask (ICM) model :class:`~isps_torch.gp.multitask.MultitaskDriftGP` (the data,
the prediction methods, save/load) is in their common base :class:`_DriftGPBase`.
"""

from __future__ import annotations

import os
import pickle
import secrets
from collections.abc import Sequence
from pathlib import Path
from typing import Any, ClassVar

import torch
from torch import Tensor

from ._checks import prepare_training_data
from ._linalg import RELATIVE_JITTERS, sha256_of_tensors
from .model import BatchedExactGP, GPHyperparameters, make_likelihood
from .posterior import ExactPosterior
from .results import FitResult

FILE_FORMAT = "isps_torch.DriftGP"
FILE_VERSION = 1
_POSTERIOR_BUFFERS = (
    "train_x",
    "alpha",
    "cholesky",
    "lengthscales",
    "signal_variance",
    "noise_variance",
    "jitter",
)
#: ``format`` tag of a saved multitask model (``DriftGP.load`` dispatches on it; the class is in ``multitask``).
_MULTITASK_FILE_FORMAT = "isps_torch.MultitaskDriftGP"


class GPFileError(ValueError):
    """A file that :meth:`DriftGP.load` refuses: not a DriftGP file, unsafe (a pickle that would run code),
    corrupt, or whose training data do not match the stored SHA-256."""


class _DriftGPBase:
    """What :class:`DriftGP` and :class:`~isps_torch.gp.multitask.MultitaskDriftGP` share: the training data,
    the exported posterior (``.posterior``, which does the work), the GPyTorch model (``.model``), the
    prediction methods and the file format (:meth:`save`, :meth:`load`).

    Not a public class: ``isinstance(gp, DriftGP)`` stays the test for the independent model with a scalar
    kernel per output (the RKHS and deterministic bounds need it). A subclass sets the class attributes below
    and implements :meth:`_make_model`, :meth:`_hyperparameter_buffers` and ``jitter``.
    """

    #: The exported posterior: ``posterior_class.from_data(train_x, train_y, hyperparameters,
    #: relative_jitters=...)`` builds it and ``posterior_class(*buffers)`` (in the order of
    #: :attr:`posterior_buffers`) restores it from a file.
    posterior_class: ClassVar[type]
    hyperparameters_class: ClassVar[type]
    fit_result_class: ClassVar[type]
    file_format: ClassVar[str]
    file_version: ClassVar[int]
    posterior_buffers: ClassVar[tuple[str, ...]]

    def __init__(
        self,
        train_x: Tensor,
        train_y: Tensor,
        hyperparameters: Any,
        *,
        fit_result: FitResult | None = None,
        relative_jitters: Sequence[float] = RELATIVE_JITTERS,
        _posterior: torch.nn.Module | None = None,
    ) -> None:
        train_x, train_y = prepare_training_data(train_x, train_y)
        self.train_x = train_x.detach()
        self.train_y = train_y.detach()
        self.hyperparameters = hyperparameters
        self.fit_result = fit_result
        self.posterior = (
            _posterior
            if _posterior is not None
            else self.posterior_class.from_data(
                self.train_x, self.train_y, hyperparameters, relative_jitters=relative_jitters
            )
        )
        self.model = self._make_model()
        self.model.eval()
        self.data_sha256 = sha256_of_tensors(self.train_x, self.train_y)

    def _make_model(self) -> torch.nn.Module:
        """The GPyTorch model with :attr:`hyperparameters` (its noise includes the posterior's jitter)."""
        raise NotImplementedError

    @staticmethod
    def _hyperparameter_buffers(posterior: Any, hp: Any) -> tuple[tuple[Tensor, ...], tuple[Tensor, ...]]:
        """``(stored, given)``: the posterior's hyperparameter buffers and the same from ``hp`` (a loaded file
        is refused when they differ)."""
        raise NotImplementedError

    # ------------------------------------------------------------------ sizes
    @property
    def num_outputs(self) -> int:
        """``n``."""
        return self.train_y.shape[-1]

    @property
    def input_dim(self) -> int:
        """``D``."""
        return self.train_x.shape[-1]

    @property
    def num_train(self) -> int:
        """``N``."""
        return self.train_x.shape[0]

    # ------------------------------------------------------------------ prediction
    def mean(self, x: Tensor) -> Tensor:
        """``mu_i(x)`` ``(..., n)`` for ``x`` ``(..., D)`` (eq. (mean_i))."""
        return self.posterior.mean(x)

    def variance(self, x: Tensor) -> Tensor:
        """``rho_i^2(x)`` ``(..., n)`` (eq. (variance_i))."""
        return self.posterior.variance(x)

    def std(self, x: Tensor) -> Tensor:
        """``rho_i(x)`` ``(..., n)``."""
        return self.posterior.std(x)

    def __call__(self, x: Tensor) -> Tensor:
        return self.posterior.mean(x)

    def mean_jet(self, derivatives):
        """Closed-form derivatives of ``mu_i`` along a curve (see :meth:`ExactPosterior.mean_jet`): lets the
        controller take its analytic fast path when given a ``DriftGP`` rather than its ``.posterior``."""
        return self.posterior.mean_jet(derivatives)

    def mean_jet_partial(self, derivatives):
        """See :meth:`ExactPosterior.mean_jet_partial`."""
        return self.posterior.mean_jet_partial(derivatives)

    def to(self, device: torch.device | str):
        """Move the posterior (and the GPyTorch model) to ``device``; returns ``self``."""
        self.posterior.to(device)
        self.model.to(device)
        return self

    # ------------------------------------------------------------------ persistence
    def save(self, path: str | os.PathLike) -> Path:
        """Write the model to ``path`` with ``torch.save``: a dict of plain tensors, strings and numbers only,
        so that :meth:`load` can read it with ``torch.load(weights_only=True)``. The file is written
        atomically, with the SHA-256 of the training data and of the posterior buffers."""
        return save_model_file(self, path, self.file_format, self.file_version, self.posterior_buffers)

    @classmethod
    def _kind_name(cls) -> str:
        """The model's name in the file errors (``"DriftGP"``, ``"MultitaskDriftGP"``)."""
        return cls.file_format.rsplit(".", 1)[-1]

    @classmethod
    def load(cls, path: str | os.PathLike, *, map_location: torch.device | str = "cpu"):
        """Read a file written by :meth:`save` (``torch.load(weights_only=True)``: no code runs on load).

        Raises:
            FileNotFoundError: no such file.
            GPFileError: not a file of this kind, an unsafe or corrupt pickle, or a SHA-256 mismatch.
        """
        path = Path(path)
        return cls._from_payload(path, read_model_file(path, cls._kind_name()), map_location)

    @classmethod
    def _from_payload(cls, path: Path, payload: Any, map_location):
        """The model from a file's ``payload`` (as read by :func:`read_model_file`), every SHA-256 and the
        hyperparameters checked against the posterior buffers, on ``map_location``."""
        kind = cls._kind_name()
        if not isinstance(payload, dict) or payload.get("format") != cls.file_format:
            raise GPFileError(f"{str(path)!r} is not a {kind} file (no format tag {cls.file_format!r})")
        if payload.get("version") != cls.file_version:
            raise GPFileError(f"{str(path)!r}: unsupported {kind} file version {payload.get('version')!r}")
        try:
            train_x, train_y = payload["train_x"], payload["train_y"]
            post_buffers = payload["posterior"]
            digest = sha256_of_tensors(train_x, train_y)
            if digest != payload["data_sha256"]:
                raise GPFileError(
                    f"{str(path)!r}: the training data do not match their stored SHA-256 "
                    "(file altered or corrupt)"
                )
            tensors = [post_buffers[k] for k in cls.posterior_buffers]
            if sha256_of_tensors(*tensors) != payload["posterior_sha256"]:
                raise GPFileError(f"{str(path)!r}: the posterior buffers do not match their stored SHA-256")
            if not torch.equal(post_buffers["train_x"], train_x):
                raise GPFileError(f"{str(path)!r}: the posterior's inputs differ from the training data")
            hp = cls.hyperparameters_class.from_dict(payload["hyperparameters"])
            fit = (
                cls.fit_result_class.from_dict(payload["fit_result"])
                if payload["fit_result"] is not None
                else None
            )
            posterior = cls.posterior_class(*tensors)
            stored, given = cls._hyperparameter_buffers(posterior, hp)
            if not all(
                a.shape == b.shape and torch.allclose(a, b, rtol=1e-12, atol=0.0)
                for a, b in zip(stored, given, strict=True)
            ):
                raise GPFileError(f"{str(path)!r}: the hyperparameters do not match the posterior's buffers")
        except GPFileError:
            raise
        except (KeyError, TypeError, ValueError, AttributeError) as exc:
            raise GPFileError(f"{str(path)!r}: malformed {kind} file: {exc!r}") from exc
        model = cls(train_x, train_y, hp, fit_result=fit, _posterior=posterior)
        return model.to(map_location)

    def __repr__(self) -> str:
        method = self.fit_result.method if self.fit_result is not None else "fixed"
        return (
            f"{self._kind_name()}(n={self.num_outputs}, D={self.input_dim}, N={self.num_train}, "
            f"method={method!r}, hyperparameters={self.hyperparameters})"
        )


class DriftGP(_DriftGPBase):
    """The GP model of one unknown drift ``f_i``: ``n`` independent exact SE-kernel GPs on ``nu_i``.

    Usually made by :func:`~isps_torch.gp.fit.fit_gp`. Calling it evaluates the posterior mean ``mu_i``.

    Args:
        train_x: ``(N, D)`` inputs ``nu_i`` (converted to float64, with a warning if lower precision).
        train_y: ``(N, n)`` targets ``y_i``.
        hyperparameters: used exactly as given.
        fit_result: how they were obtained (``None``: a ``"fixed"`` result is not computed).
        relative_jitters: allowed Cholesky jitters, relative to the mean diagonal (``()`` forbids any).

    Attributes:
        train_x, train_y, hyperparameters, fit_result: as given.
        posterior: the :class:`ExactPosterior` (mean, variance, std; differentiable to any order).
        model: the GPyTorch :class:`BatchedExactGP` with the same hyperparameters (its noise includes the
            jitter, so that both are the same GP); kept for checks and GPyTorch tooling.
        data_sha256: SHA-256 of the training data.
    """

    posterior_class = ExactPosterior
    hyperparameters_class = GPHyperparameters
    fit_result_class = FitResult
    file_format = FILE_FORMAT
    file_version = FILE_VERSION
    posterior_buffers = _POSTERIOR_BUFFERS

    hyperparameters: GPHyperparameters
    posterior: ExactPosterior
    model: BatchedExactGP

    def _make_model(self) -> BatchedExactGP:
        model = BatchedExactGP(
            self.train_x, self.train_y, make_likelihood(self.num_outputs, dtype=self.train_x.dtype)
        )
        model.set_hyperparameters(self.hyperparameters, extra_noise=self.posterior.jitter)
        return model

    @staticmethod
    def _hyperparameter_buffers(posterior: ExactPosterior, hp: GPHyperparameters):
        return (
            (posterior.signal_variance, posterior.lengthscales, posterior.noise_variance),
            (hp.signal_variance(), hp.lengthscale_tensor(), hp.noise_variance()),
        )

    @property
    def jitter(self) -> tuple[float, ...]:
        """Per output, the diagonal jitter the Cholesky of ``K + rho_f^2 I`` needed (0: none)."""
        return tuple(self.posterior.jitter.tolist())

    def predict_gpytorch(self, x: Tensor) -> tuple[Tensor, Tensor]:
        """GPyTorch's own latent predictive ``(mean, variance)``, ``(M, n)`` each, exact Cholesky path."""
        return self.model.predict(x)

    @classmethod
    def load(cls, path: str | os.PathLike, *, map_location: torch.device | str = "cpu") -> DriftGP:
        """Read a file written by :meth:`save` (``torch.load(weights_only=True)``: no code runs on load).

        The posterior buffers are restored as saved, so predictions are identical to the saved model's. A file
        written by :meth:`~isps_torch.gp.multitask.MultitaskDriftGP.save` is loaded as that model (same
        interface), so that a run's ``model/gp_f<i>.pt`` loads whatever ``gp.kind`` made it.

        Raises:
            FileNotFoundError: no such file.
            GPFileError: not a DriftGP file, an unsafe or corrupt pickle, or data that do not match their
                SHA-256.
        """
        path = Path(path)
        payload = read_model_file(path, "DriftGP")
        if isinstance(payload, dict) and payload.get("format") == _MULTITASK_FILE_FORMAT:
            from .multitask import MultitaskDriftGP  # a multitask (ICM) model: same interface

            return MultitaskDriftGP._from_payload(path, payload, map_location)
        return cls._from_payload(path, payload, map_location)


def save_model_file(
    model: Any, path: str | os.PathLike, fmt: str, version: int, buffers: Sequence[str]
) -> Path:
    """Write ``model`` (a :class:`DriftGP` or a multitask one) to ``path`` with ``torch.save``: a dict of plain
    tensors, strings and numbers only (readable with ``torch.load(weights_only=True)``), with the SHA-256 of the
    posterior ``buffers``, written atomically."""
    path = Path(path)
    payload: dict[str, Any] = {
        "format": fmt,
        "version": version,
        "train_x": model.train_x.detach().cpu().contiguous(),
        "train_y": model.train_y.detach().cpu().contiguous(),
        "data_sha256": model.data_sha256,
        "hyperparameters": model.hyperparameters.to_dict(),
        "posterior": {k: getattr(model.posterior, k).detach().cpu().contiguous() for k in buffers},
        "fit_result": model.fit_result.to_dict() if model.fit_result is not None else None,
    }
    payload["posterior_sha256"] = sha256_of_tensors(*payload["posterior"].values())
    # same temporary-name convention as the run folder (".<name>.<random>.tmp"), so that a write cut short is
    # recognised as such by `isps-torch inspect`
    tmp = path.with_name(f".{path.name}.{secrets.token_hex(4)}.tmp")
    torch.save(payload, tmp)
    os.replace(tmp, path)
    return path


def read_model_file(path: Path, kind: str) -> Any:
    """``torch.load(path, weights_only=True)`` (no code runs on load), with clear errors for a missing, unsafe or
    foreign file; ``kind`` names the model in the messages."""
    if not path.is_file():
        raise FileNotFoundError(f"no {kind} file at {str(path)!r}")
    try:
        return torch.load(path, map_location="cpu", weights_only=True)
    except pickle.UnpicklingError as exc:
        raise GPFileError(
            f"{str(path)!r} was refused: it is not a plain-tensor file (torch.load(weights_only=True) "
            f"rejected it; it may contain code to run on load): {exc}"
        ) from exc
    except Exception as exc:  # noqa: BLE001 - any other failure to parse: a corrupt or foreign file
        raise GPFileError(f"{str(path)!r} is not a readable {kind} file: {exc}") from exc
