# Multivariate linear Gaussian state-space model.
name: lgssm
d: 2
variant: code   # code: only theta1 shifts; paper: theta2 0.5 I -> 10 I as well
lr: 0.002
