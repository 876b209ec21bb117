"""The environment APIs (PettingZoo AEC and parallel, Gymnasium single policy) over the simulator."""
