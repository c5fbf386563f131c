"""The recipe history behind undo and redo: every edit is a new recipe with a label."""

from __future__ import annotations

from dataclasses import dataclass, field

from ..workflow.recipe import Recipe


@dataclass(frozen=True)
class Edit:
    """One step of the history: what was done (in words) and the recipe after it."""

    label: str
    recipe: Recipe
    key: str | None = None  # the one key the edit set, when it set one


@dataclass
class History:
    """A linear history of recipes; undo and redo move along it, a new edit after an undo
    drops the undone steps (as every editor does)."""

    steps: list[Edit] = field(default_factory=list)
    at: int = -1  # index of the current step

    @classmethod
    def start(cls, recipe: Recipe, label: str = "opened") -> History:
        return cls([Edit(label, recipe)], 0)

    @property
    def current(self) -> Recipe:
        return self.steps[self.at].recipe

    def push(
        self, label: str, recipe: Recipe, *, key: str | None = None, merge: bool = False
    ) -> bool:
        """Record ``recipe`` as the next step; False (nothing recorded) when it equals the
        current recipe, so a control set back to its value adds no step.

        ``merge``: the edit continues the last one (a slider still being dragged): when the
        last step set the same ``key`` and nothing was undone since, it is replaced rather
        than followed, and dropped when the value is back where the drag started.
        """
        if recipe == self.current:
            return False
        top = self.steps[self.at]
        if (
            merge
            and key is not None
            and top.key == key
            and self.at == len(self.steps) - 1
            and self.at > 0
        ):
            if recipe == self.steps[self.at - 1].recipe:
                self.steps.pop()
                self.at -= 1
            else:
                self.steps[self.at] = Edit(label, recipe, key)
            return True
        del self.steps[self.at + 1 :]
        self.steps.append(Edit(label, recipe, key))
        self.at += 1
        return True

    @property
    def can_undo(self) -> bool:
        return self.at > 0

    @property
    def can_redo(self) -> bool:
        return self.at < len(self.steps) - 1

    def undo(self) -> Recipe | None:
        if not self.can_undo:
            return None
        self.at -= 1
        return self.current

    def redo(self) -> Recipe | None:
        if not self.can_redo:
            return None
        self.at += 1
        return self.current

    def labels(self) -> list[tuple[str, bool]]:
        """Each step's label and whether it is the current one (oldest first)."""
        return [(e.label, i == self.at) for i, e in enumerate(self.steps)]
