"""A plug-in file that raises ``KeyboardInterrupt`` when it is imported (no Ctrl-C)."""

raise KeyboardInterrupt("the planner's own, at import")


class Never:
    def act(self, obs):
        raise AssertionError("never built")
