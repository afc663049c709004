"""The model selection after mapping: camera sharing and principal points (`stage.select_model`)."""
