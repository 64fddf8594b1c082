name: none
eps: [0.0]
