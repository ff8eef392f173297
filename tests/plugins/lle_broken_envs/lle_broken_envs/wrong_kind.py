"""An entry point that is a callable returning the wrong kind of object."""


def env_specs():
    return {"name": "WrongKind-v0"}  # a dict, not EnvSpecs
