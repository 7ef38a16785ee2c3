"""A plug-in file that calls ``sys.exit(5)`` when it is imported."""

import sys

sys.exit(5)


class Never:
    def act(self, obs):
        raise AssertionError("never built")
