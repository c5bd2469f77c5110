"""``python -m cgen_tool.app [OBJECT]``: the desktop app, as ``cgen-tool app`` starts it."""

import sys

from cgen_tool.app.cli import main

if __name__ == "__main__":
    sys.argv[1:1] = ["app"]
    main()
