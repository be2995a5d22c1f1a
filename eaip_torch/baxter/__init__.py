"""The Baxter covering task of the paper's Section V: its evaluation protocol and figures
(:mod:`eaip_torch.baxter.task`). The data generator is :mod:`eaip_torch.data.baxter`, the arm's
kinematics and the FK pose losses :mod:`eaip_torch.kinematics`."""
