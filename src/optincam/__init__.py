"""optincam: opt-in cameras.

Video in which only the people who consented to be recorded (by carrying a UWB tag)
stay visible. See the README for the pipeline and ``optincam --help`` for the commands.
"""

__version__ = "0.1.0"
