"""The built-in operators, one module each; :mod:`cgen_tool.app.registry` lists them."""
