"""A plug-in planner whose act raises."""


class Raises:
    def act(self, obs):
        raise RuntimeError("boom")
