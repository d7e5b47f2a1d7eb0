import sys

from bruce_rl.evaluation.cli import main

sys.exit(main())
