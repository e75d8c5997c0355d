"""A user's map files for the tests: real presets copied as a start, then changed (joint maps of mocap
libraries in test_jointmap.py, bone maps of characters in test_retarget.py)."""

import json


def preset_json(name, kind):
    """A real preset file's JSON ("source": a joint map, "target": a bone map), as a user would copy it."""
    from kinect_synth_addon.core.jointmap import preset_path

    return json.loads(preset_path(name, kind).read_text(encoding="utf-8"))


def write_map(tmp_path, content, name="my_map.json"):
    """A map file: bytes as they are, anything else as JSON."""
    p = tmp_path / name
    p.write_bytes(content if isinstance(content, bytes) else json.dumps(content, indent=2).encode("utf-8"))
    return p


def preset_with(name, kind, change):
    d = preset_json(name, kind)
    change(d)
    return d


def set_field(*keys, value):
    """A change that sets d[k1][k2]... = value."""
    def change(d):
        for k in keys[:-1]:
            d = d[k]
        d[keys[-1]] = value
    return change


def with_repeated_key(d, *keys, value):
    """``d`` as JSON text in which the object at ``keys[:-1]`` gives ``keys[-1]`` a second time, with ``value``
    (as a user's editor can leave it: JSON keeps the last one)."""
    sub = d
    for k in keys[:-1]:
        sub = sub[k]
    marker = "__repeated_key__"
    sub[marker] = value
    text = json.dumps(d, indent=2)
    del sub[marker]
    return text.replace(json.dumps(marker), json.dumps(keys[-1]), 1).encode("utf-8")


JSON_VALUES = (b"null", b"5", b'""', b"[]", b"{}", b"true", b"NaN", b"-Infinity", b"1e999", b"9" * 400, b"9" * 5000,
               b"[[[[1]]]]", b"[" * 3000 + b"]" * 3000, b'"\\u00e9"', b'"+Y"', b'"x"', b'"root"')


def fuzz_map_file(loader, src, tmp_path, seed, rounds=3, then=None):
    """Every mutation of the map file ``src`` (a real preset): the fuzz module's, and each value somewhere in
    it replaced by a wrong one: ``loader`` reads it or gives an error naming the file; so does ``then(map)``
    (its use) when it loads.  Returns how many loaded."""
    import numpy as np
    from fuzz import expect_clear, mutations

    rng = np.random.default_rng(seed)
    data = src.read_bytes()
    cases = mutations(data, seed, rounds)
    d = json.loads(data)
    places = []

    def walk(o, keys=()):
        if keys:
            places.append(keys)
        for k, v in (o.items() if isinstance(o, dict) else enumerate(o) if isinstance(o, list) else ()):
            walk(v, keys + (k,))

    walk(d)
    for _ in range(8 * rounds):
        keys = places[int(rng.integers(0, len(places)))]
        set_field(*keys, value="__value__")(d)
        text = json.dumps(d, indent=2).encode("utf-8")
        cases.append((f"{'.'.join(map(str, keys))} replaced", text.replace(b'"__value__"',
                                                                           JSON_VALUES[int(rng.integers(0, len(JSON_VALUES)))])))
        d = json.loads(data)
    p = tmp_path / "my_map.json"
    loaded = 0
    for kind, content in cases:
        p.write_bytes(content)
        m = expect_clear(lambda: loader(p), p, kind)
        if m is not None:
            loaded += 1
            if then is not None:
                expect_clear(lambda: then(m), p, kind)
    return loaded
