import sys

from wmrmoe_ray.cli.main import main

sys.exit(main())
