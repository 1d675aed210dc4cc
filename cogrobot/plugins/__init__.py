"""The built-in plugins: one module per family, each registering its components through the hooks in
:mod:`cogrobot.hookspecs`. The registry (:data:`cogrobot.registry.BUILTIN_MODULES`) loads them by name;
nothing else imports them, and they do not import each other (what two plugins share lives in the
layers below, e.g. :mod:`cogrobot.sim.aloha_scene`).
"""
