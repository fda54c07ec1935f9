import sys

from wmrmoe_ray.cli import main

sys.exit(main())
