from .entry import stabilize

stabilize()
