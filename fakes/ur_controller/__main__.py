import sys

from fakes.ur_controller.app import main

sys.exit(main(sys.argv[1:]))
