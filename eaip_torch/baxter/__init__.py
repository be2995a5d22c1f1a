"""The Baxter covering task of the paper's Section V: its evaluation protocol and figures
(`eaip_torch.baxter.task`). The data generator is `eaip_torch.data.baxter`, the arm's
kinematics and the FK pose losses `eaip_torch.kinematics`."""
