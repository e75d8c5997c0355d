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
