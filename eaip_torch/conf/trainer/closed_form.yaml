# The paper's fit: closed-form eqs 4, 8 and 16 with the model config's hyperparameters.
name: closed_form
