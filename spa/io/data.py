"""What the log API takes and gives: :class:`Channel` (to write), :class:`LogData` (read),
:class:`LogError`, and the ``spa`` provenance metadata record."""

from __future__ import annotations

import platform
import tomllib
from dataclasses import dataclass
from importlib import metadata as importlib_metadata

from models.series import Series
from models.errors import SpaError


class LogError(SpaError):
    """A log that cannot be read or written: the message is one line for the user."""


@dataclass
class Channel:
    """One channel to write: ``series`` fields must match the schema (see :func:`spa.io.schema_for_topic`)."""

    topic: str
    schema_name: str
    series: Series


@dataclass
class LogData:
    """What :func:`spa.io.read_log` found. ``damage`` is None for an intact log, else what was
    salvaged (and what was skipped)."""

    path: str
    channels: dict[str, Series]
    schemas: dict[str, str]
    metadata: dict[str, dict[str, str]]
    attachments: dict[str, bytes]
    damage: str | None
    file_size_bytes: int

    def params(self, name: str = "params.toml"):
        """The :class:`models.params.Params` stored in attachment ``name`` (laid over the defaults)."""
        from models import params as model_params

        if name not in self.attachments:
            raise LogError(f"{self.path}: the log has no attachment {name!r}")
        try:
            table = tomllib.loads(self.attachments[name].decode("utf-8"))
        except (UnicodeDecodeError, tomllib.TOMLDecodeError) as exc:
            raise LogError(f"{self.path}: attachment {name!r} is not valid TOML ({exc})") from None
        return model_params.from_dict(table, source=f"{self.path}:{name}")


def version(package: str) -> str:
    """The installed version of ``package``, or "not installed"."""
    try:
        return importlib_metadata.version(package)
    except importlib_metadata.PackageNotFoundError:
        return "not installed"


def provenance(created_by: str, **extra: object) -> dict[str, dict[str, str]]:
    """The ``spa`` metadata record: who wrote the log, ``extra`` (seed, scenario, ...) and versions."""
    record = {"created_by": created_by, **{k: str(v) for k, v in extra.items()},
              "spa_version": version("spa-estimation"), "python": platform.python_version(),
              "numpy": version("numpy"), "gtsam": version("gtsam"), "mcap": version("mcap")}
    return {"spa": record}
