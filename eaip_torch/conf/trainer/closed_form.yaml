# @package _global_
# The paper's fit: closed-form eqs 4, 8 and 16 with the model config's hyperparameters. No
# Lightning is imported (the logger and callbacks groups are not used).
trainer: null
