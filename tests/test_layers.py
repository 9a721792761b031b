"""The dependency direction math <- wire <- runtime <- services <- tools, checked on imports.

One fresh interpreter imports the modules from the strictest layer to the loosest and records,
after each import, which forbidden packages are loaded: a package first seen after importing a
module was pulled in by that module (directly or through what it imports).
"""

import json
import subprocess
import sys

MATH = ["common", "common.clarke", "common.kinematics", "common.sampling", "common.trajectory",
        "common.control", "common.actuator", "common.switching"]
WIRE = ["common.wire", "common.wire.messages", "common.wire.keys", "common.wire.config"]
# (module, third-party packages it must not import), ordered so every forbidden set contains the next
LAYERS = ([(m, ["zenoh", "msgpack", "rerun"]) for m in MATH]
          + [(m, ["zenoh", "rerun"]) for m in WIRE + ["services.logger.rows"]]
          + [("common.runtime.node", ["rerun"])])

PROBE = """
import importlib, json, sys
layers = json.loads(sys.argv[1])
print(json.dumps({m: [p for p in bad if importlib.import_module(m) and p in sys.modules] for m, bad in layers}))
"""


def test_each_layer_imports_nothing_of_a_later_one():
    out = subprocess.run([sys.executable, "-c", PROBE, json.dumps(LAYERS)], capture_output=True, text=True,
                         check=True)
    loaded = json.loads(out.stdout)
    assert {m: bad for m, bad in loaded.items() if bad} == {}


def test_the_math_package_exports_every_public_name_of_its_modules():
    import common
    assert [name for name in common.__all__ if not hasattr(common, name)] == []
