# The callbacks a trainer=lightning run gets. Add more with a list of options:
#   callbacks=[default,early_stopping,rich_progress_bar]
defaults:
  - model_checkpoint
