# Selected with: python -m cocktail.main --config-dir docs/examples/user_plant/conf system=pendulum_ode
name: pendulum_ode
ode: my_plants.pendulum.rhs   # ds/dt; u is held over each period tau
substeps: 10                  # RK4 substeps per period in simulation; the verifier encloses the exact flow
state_names: [theta, omega]
tau: 0.05
horizon: 100
safe: {low: [-0.8, -3.0], high: [0.8, 3.0]}
init: {low: [-0.3, -0.3], high: [0.3, 0.3]}
control: {low: [-8.0], high: [8.0]}
disturbance: [0.0, 0.01]
params: {g: 9.8, l: 1.0, m: 1.0, b: 0.1}
