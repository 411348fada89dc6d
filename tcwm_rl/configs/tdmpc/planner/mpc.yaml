# Act by MPPI search over the world model (LatentMPC): TD-MPC2 and TD-MPC.
mode: mpc
