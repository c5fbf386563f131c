"""Recipe edits by dotted key, validated by the recipe's own models.

Keys are dotted paths into the recipe's tables as the TOML file spells them: ``voxel``,
``roi.radius``, ``approach.1.angle_deg``, ``flange.0.line``, ``porous.a.cell_size``,
``guided.curves.0``. A refused value is a :class:`~bonescaffold.errors.ParameterError`
whose ``key`` is the key edited (the studio shows it next to the control that made it; a
design study names it in the design's row).
"""

from __future__ import annotations

from typing import Any

from pydantic import ValidationError

from ..errors import BonescaffoldError, ParameterError
from .recipe import Recipe, check_resources


def get_key(recipe: Recipe, key: str) -> Any:
    """The value at a dotted key (JSON form: tuples as lists), or None if absent."""
    node: Any = recipe.model_dump(mode="json")
    for part in key.split("."):
        if isinstance(node, list):
            i = int(part)
            if not 0 <= i < len(node):
                return None
            node = node[i]
        elif isinstance(node, dict):
            if part not in node:
                return None
            node = node[part]
        else:
            return None
    return node


def set_key(recipe: Recipe, key: str, value: Any) -> Recipe:
    """``recipe`` with ``key`` set to ``value`` (``None`` deletes a table entry or list item,
    e.g. ``porous.b``, ``flange.1``, ``approach.1``, ``guided.curves.0``), validated.

    Raises
    ------
    ParameterError
        One line naming ``key`` and what the recipe's models refuse.
    """
    data = recipe.model_dump(mode="json")
    parts = key.split(".")
    node: Any = data
    for depth, part in enumerate(parts[:-1]):
        node = _child(node, part, key, create=parts[depth + 1] if depth + 1 < len(parts) else "")
    last = parts[-1]
    if isinstance(node, list):
        i = _index(last, len(node), key, append=value is not None)
        if value is None:
            del node[i]
        elif i == len(node):
            node.append(value)
        else:
            node[i] = value
    elif isinstance(node, dict):
        if value is None:
            node.pop(last, None)
        else:
            node[last] = value
    else:
        raise ParameterError(f"{key} is not a recipe key", key=key)
    return validated(data, key)


def validated(data: dict, key: str) -> Recipe:
    """A recipe from its JSON form; a refusal names ``key`` (the edit that made it)."""
    try:
        out = Recipe.model_validate(data)
    except ValidationError as exc:
        err = exc.errors()[0]
        where = ".".join(str(x) for x in err["loc"])
        msg = err["msg"].removeprefix("Value error, ")
        raise ParameterError(
            f"{msg}" + (f" (at {where})" if where and where != key else ""), key=key
        ) from exc
    try:
        check_resources(out)
    except BonescaffoldError as exc:
        raise ParameterError(exc.text.removeprefix("<recipe>: "), key=key) from exc
    return out


def _child(node: Any, part: str, key: str, create: str) -> Any:
    if isinstance(node, list):
        return node[_index(part, len(node), key)]
    if isinstance(node, dict):
        if part not in node or node[part] is None:
            node[part] = [] if create.isdigit() else {}
        return node[part]
    raise ParameterError(f"{key} is not a recipe key", key=key)


def _index(part: str, n: int, key: str, *, append: bool = False) -> int:
    """The list index ``part`` of a list of ``n`` items (``n`` itself too when ``append``)."""
    try:
        i = int(part)
    except ValueError:
        raise ParameterError(f"{key}: {part!r} is not a list index", key=key) from None
    if not 0 <= i < n + int(append):
        raise ParameterError(f"{key}: there is no item {i} (there are {n})", key=key)
    return i


__all__ = ["get_key", "set_key", "validated"]
