"""Grid geometry for the maze envs: free-cell masks, BFS distances, shortest paths and SPL."""

from collections import deque
from collections.abc import Sequence

import numpy as np

Cell = tuple[int, int]

#: The 4-connected moves as ``(d_row, d_col)``: up, down, left, right (the ball in PointMaze cannot squeeze
#: diagonally between two wall blocks either).
NEIGHBOURS: tuple[Cell, ...] = ((-1, 0), (1, 0), (0, -1), (0, 1))


def free_mask(maze_map: Sequence[Sequence[int | str]]) -> np.ndarray:
    """
    Boolean mask of the cells an agent can occupy.

    :param maze_map: gymnasium-robotics style map, a list of rows where ``1`` is a wall and anything else
        (``0``, ``"g"``, ``"r"``, ``"c"``) is free.
    :return: array of shape ``(rows, cols)``, ``True`` where free
    """
    rows = {len(row) for row in maze_map}
    if len(rows) != 1:
        raise ValueError(f"maze_map rows must all have the same length, got lengths {sorted(rows)}")
    return np.array([[cell != 1 for cell in row] for row in maze_map], dtype=bool)


def bfs_distances(free: np.ndarray, source: Cell) -> np.ndarray:
    """
    Shortest number of 4-connected moves from ``source`` to every cell.

    :param free: boolean mask from :func:`free_mask`
    :param source: ``(row, col)`` of a free cell
    :return: int array shaped like ``free``; ``-1`` for walls and unreachable cells
    """
    if not free[source]:
        raise ValueError(f"BFS source {source} is a wall cell; pick a free cell")
    dist = np.full(free.shape, -1, dtype=np.int64)
    dist[source] = 0
    queue = deque([source])
    n_rows, n_cols = free.shape
    while queue:
        row, col = queue.popleft()
        for d_row, d_col in NEIGHBOURS:
            r, c = row + d_row, col + d_col
            if 0 <= r < n_rows and 0 <= c < n_cols and free[r, c] and dist[r, c] < 0:
                dist[r, c] = dist[row, col] + 1
                queue.append((r, c))
    return dist


def shortest_path(free: np.ndarray, start: Cell, goal: Cell) -> list[Cell]:
    """
    One shortest 4-connected path of cells from ``start`` to ``goal``, both included.

    :param free: boolean mask from :func:`free_mask`
    :param start: ``(row, col)`` of the first cell
    :param goal: ``(row, col)`` of the last cell
    :return: the cells in order; ``[start]`` when ``start == goal``
    """
    dist = bfs_distances(free, goal)
    if dist[start] < 0:
        raise ValueError(f"cell {goal} is unreachable from {start}")
    path = [start]
    while path[-1] != goal:
        path.append(downhill_neighbour(dist, path[-1]))
    return path


def downhill_neighbour(dist: np.ndarray, cell: Cell) -> Cell:
    """
    The first neighbour (in :data:`NEIGHBOURS` order) one BFS step closer to the BFS source.

    :param dist: distances from :func:`bfs_distances`
    :param cell: a reachable cell that is not the source
    :return: ``(row, col)`` of that neighbour
    """
    row, col = cell
    closer = dist[row, col] - 1
    n_rows, n_cols = dist.shape
    for d_row, d_col in NEIGHBOURS:
        r, c = row + d_row, col + d_col
        if closer >= 0 and 0 <= r < n_rows and 0 <= c < n_cols and dist[r, c] == closer:
            return (r, c)
    raise ValueError(f"cell {cell} has no neighbour closer to the BFS source (is it the source or unreachable?)")


def spl(success: bool, shortest_length: float, path_length: float) -> float:
    """
    Success weighted by path length for one episode (Anderson et al., 2018): ``S * L* / max(L, L*)``.

    :param success: whether the episode reached the goal
    :param shortest_length: ``L*``, the shortest path length from the start to the goal
    :param path_length: ``L``, the length of the path the agent actually travelled
    :return: a value in ``[0, 1]``
    """
    if not success:
        return 0.0
    longest = max(path_length, shortest_length)
    return 1.0 if longest <= 0.0 else float(shortest_length / longest)
