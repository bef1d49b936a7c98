"""The recipes (YAML), installed as the package `moca3d_cli.pipelines` so `recipe_path(name)` finds them."""
