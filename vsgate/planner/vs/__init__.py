"""The velocity sinking (VS) stages on a grid: limit curves, segment rows, PMV passes, sinking, the grid and its rows, and the C backend that runs them."""
