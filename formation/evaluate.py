"""``python -m formation.evaluate``: the evaluation command line (:mod:`formation.evaluation.cli`).

``from formation.evaluate import evaluate, to_markdown`` (the import of formation 0.1) keeps
working; new code imports them from :mod:`formation.evaluation`.
"""

import sys

from formation.evaluation import evaluate, to_markdown
from formation.evaluation.cli import main

__all__ = ["evaluate", "main", "to_markdown"]

if __name__ == "__main__":
    sys.exit(main())
