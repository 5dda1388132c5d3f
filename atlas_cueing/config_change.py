"""A change of configuration, checked once, the same way wherever it happens.

The configuration store (PUT, PATCH, rollback over the API) and every running stage
(taking a revision published by the api stage) call :func:`with_section` or
:func:`with_sections`: the whole
config is validated by the one pydantic model, then against the machine envelope
(:func:`atlas_cueing.envelope.envelope_problems`; paths and API host too when the envelope
is bound to an install), then for fitness to drive the machine (:func:`drivable_problems`).
A refused change raises :class:`ChangeRefusedError` with the field and the reason, and
nothing changes anywhere.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

from pydantic import ValidationError

from .config import SECTIONS, PlatformConfig
from .envelope import MachineEnvelope, confinement_problems, envelope_problems, process_envelope
from .kinematics import analyse, geometry_from_config
from .washout import design


class ChangeRefusedError(ValueError):
    """A change that cannot be accepted. ``status`` is the HTTP code that says why;
    ``detail`` a message or a list of ``{"field", "reason"}``."""

    def __init__(self, status: int, detail: Any) -> None:
        super().__init__(str(detail))
        self.status = status
        self.detail = detail


def merge_patch(target: Any, patch: Any) -> Any:
    """RFC 7396 JSON merge patch: objects merge recursively, null deletes, else replace."""
    if not isinstance(patch, dict):
        return patch
    out = dict(target) if isinstance(target, dict) else {}
    for k, v in patch.items():
        if v is None:
            out.pop(k, None)
        else:
            out[k] = merge_patch(out.get(k), v)
    return out


def drivable_problems(cfg: PlatformConfig) -> list[tuple[str, str]]:
    """What makes a valid config unfit to drive the machine: (field, reason) pairs.

    A singular geometry is a valid *description* (``kinematics report`` analyses it), but
    no stage may drive a platform with it; nor with a filter that discretises unstable.
    """
    out: list[tuple[str, str]] = []
    an = analyse(geometry_from_config(cfg.geometry))
    if an.singular:
        out.append(("geometry", "architecture-singular: " + "; ".join(an.reasons)))
    try:
        design(cfg)
    except ValueError as err:
        out.append(("cueing", f"filter design failed: {err}"))
    return out


def _refuse(problems: list[tuple[str, str]]) -> None:
    if problems:
        raise ChangeRefusedError(422, [{"field": f, "reason": r} for f, r in problems])


#: What finds a valid config's problems for driving: (field, reason) pairs.
DrivableCheck = Callable[[PlatformConfig], list[tuple[str, str]]]


def validated(data: Any, envelope: MachineEnvelope | None = None,
              drivable: DrivableCheck = drivable_problems) -> PlatformConfig:
    """A whole config from decoded JSON/YAML, valid, inside ``envelope`` and fit to drive,
    or 422 naming every field and reason. ``envelope`` None: this process's envelope
    (:func:`atlas_cueing.envelope.process_envelope`, the embedded default unless a stage
    was started with another). ``drivable``: :func:`drivable_problems`, or the same check
    run elsewhere (a stage on the control path has its filter design done in a helper
    process, off its GIL)."""
    if not isinstance(data, dict):
        why = f"expected an object, got {type(data).__name__}"
        raise ChangeRefusedError(422, [{"field": "(top level)", "reason": why}])
    try:
        cfg = PlatformConfig.model_validate(data)
    except ValidationError as err:
        raise ChangeRefusedError(422, [{"field": ".".join(str(x) for x in e["loc"]) or "(top level)",
                                        "reason": e["msg"].removeprefix("Value error, ")}
                                       for e in err.errors()]) from None
    env = process_envelope() if envelope is None else envelope
    _refuse(envelope_problems(cfg, env) + confinement_problems(cfg, env))
    _refuse(drivable(cfg))
    return cfg


def with_section(cfg: PlatformConfig, section: str, value: Any, patch: bool = False,
                 envelope: MachineEnvelope | None = None,
                 drivable: DrivableCheck = drivable_problems) -> PlatformConfig:
    """``cfg`` with one section replaced (``patch``: merged, RFC 7396), validated whole.

    Raises :class:`ChangeRefusedError`: 404 for an unknown section, 422 (field and reason)
    for a value that is invalid, beyond ``envelope`` (None: as in :func:`validated`) or unfit
    to drive.
    """
    if patch and section in SECTIONS and isinstance(value, dict):
        value = merge_patch(cfg.model_dump(mode="json").get(section) or {}, value)
    return with_sections(cfg, {section: value}, envelope, drivable)


def with_sections(cfg: PlatformConfig, values: dict[str, Any],
                  envelope: MachineEnvelope | None = None,
                  drivable: DrivableCheck = drivable_problems) -> PlatformConfig:
    """``cfg`` with every section of ``values`` replaced at once, validated whole once (a
    revision that changes several sections is one change: no half-applied mixture of old
    and new is ever checked or driven). Raises :class:`ChangeRefusedError` as
    :func:`with_section`."""
    data = cfg.model_dump(mode="json")
    for section, value in values.items():
        if section not in SECTIONS:
            raise ChangeRefusedError(404, f"unknown section {str(section)[:40]!r}; sections are: {', '.join(SECTIONS)}")
        if not isinstance(value, dict):
            raise ChangeRefusedError(422, [{"field": section,
                                            "reason": f"expected an object, got {type(value).__name__}"}])
        data[section] = value
    return validated(data, envelope, drivable)
