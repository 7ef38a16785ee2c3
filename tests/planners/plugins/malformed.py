"""Classes that are not plug-in planners."""


class NoAct:
    def reset(self, scenario, geometry):
        pass


class NeedsArgs:
    def __init__(self, gain):
        self.gain = gain

    def act(self, obs):
        return None


class BadKind:
    action_kind = "teleport"

    def act(self, obs):
        return None
