"""Environment APIs over the simulator: PettingZoo AEC and parallel, Gymnasium single policy."""
