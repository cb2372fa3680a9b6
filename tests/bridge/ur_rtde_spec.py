"""Stand-ins for ur-rtde's interfaces whose every call is checked against the genuine
bindings' signatures.

pybind11 methods carry no Python signature (`inspect.signature` raises and a plain
`create_autospec` accepts anything), so `spec_class` rebuilds each method's signature from
the first line of its `__doc__` ("servoL(self: ..., arg0: list[float], ...) -> bool"; an
overloaded one lists each form) and refuses a call that binds to none, or whose arguments
are not of the annotated types, with the TypeError pybind11 would raise. The call then goes
to a stand-in object's method of the same name; a method the stand-in lacks raises, so a
test cannot call what the stand-in does not model.
"""
from __future__ import annotations

import inspect
import numbers
import re

_SIG = re.compile(r"^(?:\d+\. )?(\w+)\((.*)\) -> (.+)$")


def _split_params(text: str) -> list:
    out, depth, cur = [], 0, ""
    for ch in text:
        if ch in "[(<":
            depth += 1
        elif ch in "])>":
            depth -= 1
        if ch == "," and depth == 0:
            out.append(cur.strip())
            cur = ""
        else:
            cur += ch
    if cur.strip():
        out.append(cur.strip())
    return out


def _default(text: str):
    try:
        return eval(text, {"__builtins__": {}}, {"True": True, "False": False, "None": None})
    except Exception:
        return text  # an enum's repr (<Flags.FLAG_UPLOAD_SCRIPT: 1>): a default all the same


def signatures(method) -> list:
    """[(inspect.Signature, {name: annotation text})] of a pybind11 method, from its docstring."""
    sigs = []
    for line in (method.__doc__ or "").splitlines():
        m = _SIG.match(line.strip())
        if not m or m.group(1) != method.__name__:
            continue
        params, notes = [], {}
        for i, part in enumerate(_split_params(m.group(2))):
            name, _, rest = part.partition(":")
            ann, _, default = rest.partition("=")
            name, ann = name.strip(), ann.strip()
            if i == 0 and name == "self":
                continue
            kind = (inspect.Parameter.POSITIONAL_ONLY if re.fullmatch(r"arg\d+", name)
                    else inspect.Parameter.POSITIONAL_OR_KEYWORD)
            params.append(inspect.Parameter(name, kind, default=_default(default.strip()) if default else
                                            inspect.Parameter.empty))
            notes[name] = ann
        sigs.append((inspect.Signature(params), notes))
    return sigs


def _type_ok(value, ann: str) -> bool:
    if ann == "float":
        return isinstance(value, numbers.Real) and not isinstance(value, bool)
    if ann == "int":
        return isinstance(value, numbers.Integral) and not isinstance(value, bool)
    if ann == "bool":
        return isinstance(value, (bool, numbers.Integral))
    if ann == "str":
        return isinstance(value, str)
    if ann == "list[float]":
        try:
            return all(_type_ok(v, "float") for v in value) and not isinstance(value, (str, bytes))
        except TypeError:
            return False
    if ann == "list[list[float]]":
        try:
            return all(_type_ok(v, "list[float]") for v in value)
        except TypeError:
            return False
    return True  # timedeltas, enums, ...: not checked


def _bind(name: str, sigs: list, args, kwargs):
    errors = []
    for sig, notes in sigs:
        try:
            bound = sig.bind(*args, **kwargs)
        except TypeError as e:
            errors.append(str(e))
            continue
        bad = [k for k, v in bound.arguments.items() if not _type_ok(v, notes.get(k, ""))]
        if bad:
            errors.append(f"incompatible {', '.join(bad)}")
            continue
        bound.apply_defaults()  # the defaults are the bindings' own: not checked
        return bound
    raise TypeError(f"{name}(): incompatible function arguments ({'; '.join(errors)}); "
                    f"called with {args!r} {kwargs!r}")


def spec_class(real_cls, name: str | None = None):
    """A class with real_cls's public methods: `Spec(standin, *ctor_args)` checks the
    constructor's arguments, then routes each checked call to `standin.<method>(*args)`."""
    methods = {n: getattr(real_cls, n) for n in dir(real_cls) if not n.startswith("_")}
    ctor = signatures(real_cls.__init__)

    def __init__(self, standin, *args, **kwargs):
        bound = _bind(real_cls.__name__, ctor, args, kwargs)
        self._standin = standin
        self.constructed_with = dict(bound.arguments)
        hook = getattr(standin, "constructed", None)
        if hook is not None:
            hook(real_cls.__name__, self.constructed_with)

    body = {"__init__": __init__, "__doc__": f"Checked stand-in for {real_cls.__module__}.{real_cls.__name__}"}
    for mname, method in methods.items():
        sigs = signatures(method)
        if not sigs:
            continue

        def call(self, *args, _n=mname, _s=sigs, **kwargs):
            bound = _bind(_n, _s, args, kwargs)
            target = getattr(self._standin, _n, None)
            if target is None:
                raise AttributeError(f"the stand-in does not model {real_cls.__name__}.{_n}")
            return target(*bound.args, **bound.kwargs)
        call.__name__ = mname
        body[mname] = call
    return type(name or f"Checked{real_cls.__name__}", (), body)
