"""Neural dynamics on the paper form W z = l: VPRNN, ZNN, GNN, and the RNN of Jin et al."""
