"""mcgru's default configs (YAML), installed with the package as `mcgru.configs`; read through `mcgru.resources`."""
