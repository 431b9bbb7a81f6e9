"""Faster construction for the frozen dataclasses built on every tick (messages, agent and world state).

A frozen dataclass's generated `__init__` stores each field through `object.__setattr__` (its own
`__setattr__` refuses), which looks the method up again for every field: the column's simulation spent 17 %
of its time there. `fast_frozen_inits` gives each such class of a module an `__init__` that stores every
field through its slot's own descriptor instead: the same parameters, defaults and default factories, the
same values stored, in about half the time. It would do the same for a native class of the mypyc-compiled
engine (its attributes are getset descriptors), but the build writes every frozen dataclass of the core a
compiled `__init__` (deploy/compiled.py: `native_inits`), which this leaves alone. Nothing else of the class
changes (`__setattr__` still raises FrozenInstanceError; eq, hash, repr, replace and pickling are the
dataclass's). A class it cannot mirror exactly (keyword-only or init=False fields, InitVar, `__post_init__`,
fields kept in the instance's __dict__) keeps its own `__init__`.
"""

from __future__ import annotations

import dataclasses
import sys
import types
from typing import Any

_FIELD_DESCRIPTORS = (types.MemberDescriptorType, types.GetSetDescriptorType)
"""How a field is stored when `__init__` can set it directly: a slot, or a mypyc native class's attribute."""
_FACTORY = object()
"""The default of a parameter whose field has a default_factory: the factory runs when it is not given."""
_PREFIX = "__frozen_"
"""Of the generated function's helper names, so that no field name can collide with one (as dataclasses does)."""


def fast_frozen_inits(module_name: str) -> int:
    """Give every frozen dataclass with slotted or native fields defined in the module a descriptor-based
    `__init__`; returns how many it changed. Called at the end of each per-tick module: fast_frozen_inits(__name__)."""
    changed = 0
    for value in list(vars(sys.modules[module_name]).values()):
        if isinstance(value, type) and value.__module__ == module_name and _eligible(value):
            value.__init__ = _slot_init(value)  # type: ignore[misc]
            changed += 1
    return changed


def _eligible(cls: type) -> bool:
    params = getattr(cls, "__dataclass_params__", None)
    if params is None or not params.frozen or hasattr(cls, "__post_init__"):
        return False
    fields = dataclasses.fields(cls)
    code = getattr(vars(cls).get("__init__"), "__code__", None)
    if code is None or code.co_filename != "<string>":  # inherited, or written by hand: not the dataclass's
        return False
    if any(name.startswith(_PREFIX) for name in code.co_names):  # already ours: a second call changes nothing
        return False
    names = code.co_varnames[1 : code.co_argcount]
    if code.co_kwonlyargcount or names != tuple(f.name for f in fields) or not all(f.init for f in fields):
        return False  # keyword-only fields or InitVars: the generated signature is not the fields in order
    return all(isinstance(cls.__dict__.get(f.name), _FIELD_DESCRIPTORS) for f in fields)


def _slot_init(cls: type) -> Any:
    p = _PREFIX
    namespace: dict[str, Any] = {f"{p}FACTORY": _FACTORY}
    params, body = [], []
    for f in dataclasses.fields(cls):
        namespace[f"{p}set_{f.name}"] = cls.__dict__[f.name].__set__
        if f.default is not dataclasses.MISSING:
            namespace[f"{p}default_{f.name}"] = f.default
            params.append(f"{f.name}={p}default_{f.name}")
        elif f.default_factory is not dataclasses.MISSING:
            namespace[f"{p}factory_{f.name}"] = f.default_factory
            params.append(f"{f.name}={p}FACTORY")
            body.append(f"    if {f.name} is {p}FACTORY:\n        {f.name} = {p}factory_{f.name}()")
        else:
            params.append(f.name)
        body.append(f"    {p}set_{f.name}(self, {f.name})")
    source = f"def __init__(self, {', '.join(params)}):\n" + "\n".join(body or ["    pass"]) + "\n"
    exec(source, namespace)  # built from the class's own field names only
    init = namespace["__init__"]
    init.__qualname__ = f"{cls.__qualname__}.__init__"
    init.__module__ = cls.__module__
    init.__wrapped__ = vars(cls)["__init__"]  # inspect.signature shows the dataclass's own: <factory>, annotations
    return init
