import os
import sys
import tempfile
from pathlib import Path

sys.path.insert(0, str(Path(__file__).parent))

# Commands given no --state-dir keep their state and run logs in $XDG_STATE_HOME/cdpr-printer: during the tests
# that is a directory of their own, not the user's (subprocesses inherit it)
os.environ["XDG_STATE_HOME"] = tempfile.mkdtemp(prefix="cdpr-printer-tests-")
# and the mode maps the input shaper caches go to $XDG_CACHE_HOME/cdpr-printer/mode-maps: one of the tests' own
# too (the Moonraker venv, ~/.cache/cdpr-printer/moonraker-venv, does not follow it)
os.environ["XDG_CACHE_HOME"] = tempfile.mkdtemp(prefix="cdpr-printer-tests-cache-")
