"""The pydantic base of every config dmpc validates: unknown keys refused, each error one line.

    class TrainConfig(Settings):
        source: ClassVar[str] = "train config"     # names the config in its errors
        steps: int = Field(20_000, ge=1)

    TrainConfig(steps=0)   # DmpcError: train config: steps: Input should be greater than or equal to 1
"""

from __future__ import annotations

from typing import Any, ClassVar

import pydantic
import pydantic_core

from dmpc.errors import DmpcError, validation_error


class Settings(pydantic.BaseModel):
    """A strict pydantic model whose construction errors are one-line :class:`DmpcError` s.

    ``source`` names the config in messages; ``section`` is the key path it sits at (prefixed to
    the key an error names), e.g. ``"env.randomization"``.
    """

    model_config = pydantic.ConfigDict(extra="forbid", allow_inf_nan=False)
    source: ClassVar[str] = ""
    section: ClassVar[str] = ""

    def __init__(self, **data: Any) -> None:
        try:
            super().__init__(**data)
        except pydantic.ValidationError as exc:
            raise self.error(exc) from None

    @classmethod
    def error(cls, exc: pydantic.ValidationError) -> DmpcError:
        """The one-line error of a validation failure of this model (unknown keys list the valid ones)."""
        return validation_error(exc, cls.source, valid=_fields_at(cls, exc.errors()[0]["loc"][:-1]),
                                prefix=cls.section)

    @classmethod
    def parse(cls, data: Any) -> Any:
        """Validate a mapping (or an instance) into a fresh instance; errors are one-line DmpcErrors."""
        if isinstance(data, cls):
            data = data.model_dump()
        if data is None:
            data = {}
        if not isinstance(data, dict):
            head = f"{cls.source}: " if cls.source else ""
            raise DmpcError(f"{head}{cls.section or '(config)'}: expected a mapping, got {type(data).__name__}")
        try:
            return cls.model_validate(data)
        except pydantic.ValidationError as exc:
            raise cls.error(exc) from None

    coerce = parse

    @classmethod
    def json_defaults(cls) -> dict[str, Any]:
        """Every field with a default, as the JSON value ``model_dump(mode="json")`` would give it."""
        out = {}
        for name, info in cls.model_fields.items():
            if not info.is_required():
                out[name] = pydantic_core.to_jsonable_python(info.get_default(call_default_factory=True))
        return out


def _fields_at(model: type[pydantic.BaseModel], path: tuple[Any, ...]) -> list[str]:
    """The field names of the (nested) model that validates the mapping at ``path``."""
    for key in path:
        f = model.model_fields.get(str(key))
        ann = getattr(f, "annotation", None) if f is not None else None
        if isinstance(ann, type) and issubclass(ann, pydantic.BaseModel):
            model = ann
        else:
            return []
    return list(model.model_fields)
