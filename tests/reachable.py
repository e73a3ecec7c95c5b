"""What an object handed to an agent leads to by its references (the agent-seam tests)."""

from __future__ import annotations


def reachable(root: object) -> list[object]:
    """Every object reachable from ``root`` through its references, not entering modules,
    classes or functions (a module-level builder's globals are not the observation's)."""
    import gc
    import types

    skip = (types.ModuleType, type, types.FunctionType, types.BuiltinFunctionType)
    seen: dict[int, object] = {}
    todo = [root]
    while todo:
        obj = todo.pop()
        if id(obj) in seen or isinstance(obj, skip):
            continue
        seen[id(obj)] = obj
        todo.extend(gc.get_referents(obj))
    return list(seen.values())
