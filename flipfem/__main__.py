"""``python -m flipfem``: the command line (:func:`flipfem.main`)."""

import sys

from flipfem import main

sys.exit(main())
