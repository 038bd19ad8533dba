"""Worked applications from the paper, one package per app (pendulum, segway), behind a registry.

Apps import the library, never the reverse: the library finds apps through
``safefilter.apps.registry`` (see there for how apps are discovered). This
file imports no app, so importing the registry stays cheap.
"""
