"""The service's settings: ``rig serve``'s flags over the environment over the defaults.

:class:`ServiceSettings` is validated data (a pydantic model, a bound and a docstring per field);
:meth:`ServiceSettings.from_env` builds it from the flags a user gave and the environment
(``FACETRACK_DATA_DIR``, ``FACETRACK_TOKEN``), raising :class:`~rig.service.errors.ServiceError`
that names the flag.
"""

from __future__ import annotations

import enum
import os
from collections.abc import Mapping
from pathlib import Path

from pydantic import BaseModel, ConfigDict, Field, ValidationError, field_validator

from rig.sim.clock import ClockKind
from rig.service.auth import token_problem
from rig.service.errors import ServiceError

__all__ = ["ServiceSettings", "LogLevel", "DEFAULT_DATA_DIR", "ENVIRONMENT"]

DEFAULT_DATA_DIR = "~/.local/share/facetrack"

#: the settings the environment may give: field -> variable
ENVIRONMENT = {"data_dir": "FACETRACK_DATA_DIR", "token": "FACETRACK_TOKEN"}


class LogLevel(enum.StrEnum):
    """uvicorn's log level."""

    critical = "critical"
    error = "error"
    warning = "warning"
    info = "info"
    debug = "debug"


class ServiceSettings(BaseModel):
    """How the service runs: its data, its address, its token, the rig it drives."""

    model_config = ConfigDict(frozen=True, extra="forbid", use_attribute_docstrings=True)

    data_dir: Path = Field(Path(DEFAULT_DATA_DIR), validate_default=True)
    """Folder of the sessions and their index (``~`` expanded); default ``$FACETRACK_DATA_DIR``."""
    host: str = "127.0.0.1"
    """Address to bind; any other than a loopback address demands a token."""
    port: int = Field(8000, ge=0, le=65535)
    """Port to bind; 0: any free port."""
    token: str | None = None
    """The token every request must carry (8-512 characters of letters, digits and ``. _ ~ + / = -``);
    default ``$FACETRACK_TOKEN``; None: none (then only a loopback address may be bound)."""
    rig_config: Path | None = None
    """Rig configuration of the hardware (:mod:`rig.config`); None: the simulated rig with its subject."""
    landmarks: Path | None = None
    """First frame's landmarks (JSON: iBUG number -> [x, y, z] mm) for tracking from the rig's devices."""
    clock: ClockKind = ClockKind.realtime
    """The simulated rig's pace."""
    log_level: LogLevel = LogLevel.info
    """uvicorn's log level."""
    poll_s: float = Field(0.25, gt=0.0, le=60.0)
    """How often the running session's figures are published and its end checked, s."""
    max_body_bytes: int = Field(64 * 1024, ge=1024, le=16 * 1024 * 1024)
    """The largest request body taken, bytes (a larger one gets 413; the service's bodies are a few hundred)."""

    @field_validator("data_dir")
    @classmethod
    def _expand_user(cls, value: Path) -> Path:
        return value.expanduser()

    @field_validator("token")
    @classmethod
    def _check_token(cls, value: str | None) -> str | None:
        problem = None if value is None else token_problem(value)
        if problem:
            raise ValueError(problem)
        return value

    @classmethod
    def checked(cls, flags: bool = False, **values) -> "ServiceSettings":
        """The settings of ``values``; ServiceError naming the first bad field (as ``--flag`` with ``flags``)."""
        try:
            return cls(**values)
        except ValidationError as exc:
            error = exc.errors()[0]
            name = str(error["loc"][0]) if error["loc"] else "settings"
            where = f"--{name.replace('_', '-')}" if flags else name
            message = error["msg"].removeprefix("Value error, ")
            if error["type"] != "value_error" and "input" in error:
                message = f"{message[:1].lower()}{message[1:]}, got {error['input']!r}"
            raise ServiceError(f"{where}: {message}") from None

    @classmethod
    def from_env(cls, environ: Mapping[str, str] | None = None, **flags) -> "ServiceSettings":
        """The settings of ``rig serve``: the ``flags`` given (None: not given) over the environment.

        An empty environment variable counts as not set.
        """
        environ = os.environ if environ is None else environ
        values = {name: environ[variable] for name, variable in ENVIRONMENT.items() if environ.get(variable)}
        values.update({name: value for name, value in flags.items() if value is not None})
        return cls.checked(flags=True, **values)
