"""`python -m cannula_jax [COMMAND ...]`: the `cannula` command.

With no arguments it runs `cannula demo --no-plot` (the paper's Fig. 3 case, printed).
"""

import sys

from ._cli import main

if __name__ == "__main__":
    # With arguments, exactly the console script (click reads them from sys.argv).
    sys.exit(main() if sys.argv[1:] else main(["demo", "--no-plot"]))
