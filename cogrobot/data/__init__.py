"""The data pipeline: episode files, importers and the LeRobot export, clips, flow videos, prepared
datasets and their torch Dataset.

It gets its components (a flow estimator) built by the caller and never looks plugins up. Submodules
import their heavy dependencies lazily; ``import cogrobot.data`` stays light.
"""
