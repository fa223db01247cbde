"""The shipped default configuration files, installed as the package ``flexserve.web_config``.

Read them with :func:`flexserve.config_loader.shipped_file` (importlib.resources), so that a
non-editable install finds them as well as a source checkout does.
"""
