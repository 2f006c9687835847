//! The static grid: size, obstacles, moves between cells, shortest paths.
//!
//! Cells are addressed by a flat index `y * width + x` ([`Cell`]); `x` is the
//! column and `y` the row, `(0, 0)` the top-left cell, as in the MovingAI
//! formats. `Up` decreases `y`.

use std::collections::VecDeque;

/// A flat cell index, `y * width + x`.
pub type Cell = u32;

/// The five actions of the CPL paper, in the order of the network's Q-values.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, Default)]
#[repr(u8)]
pub enum Action {
    #[default]
    Stay = 0,
    Up = 1,
    Down = 2,
    Left = 3,
    Right = 4,
}

impl Action {
    pub const COUNT: usize = 5;
    pub const ALL: [Action; 5] = [Action::Stay, Action::Up, Action::Down, Action::Left, Action::Right];

    /// The action with the given Q-value index, if it is one.
    pub fn from_index(i: usize) -> Option<Action> {
        Action::ALL.get(i).copied()
    }

    pub fn index(self) -> usize {
        self as usize
    }

    /// `(dx, dy)` of the move.
    pub fn delta(self) -> (i32, i32) {
        match self {
            Action::Stay => (0, 0),
            Action::Up => (0, -1),
            Action::Down => (0, 1),
            Action::Left => (-1, 0),
            Action::Right => (1, 0),
        }
    }

    /// The action that moves from `(x0, y0)` to the 4-neighbour or same cell
    /// `(x1, y1)`, if they are that close.
    pub fn between(from: (u32, u32), to: (u32, u32)) -> Option<Action> {
        let dx = to.0 as i64 - from.0 as i64;
        let dy = to.1 as i64 - from.1 as i64;
        Action::ALL.into_iter().find(|a| {
            let (ax, ay) = a.delta();
            ax as i64 == dx && ay as i64 == dy
        })
    }
}

/// Width, height and obstacles of a world.
#[derive(Debug, PartialEq, Eq)]
pub struct Grid {
    width: u32,
    height: u32,
    blocked: Vec<bool>,
}

impl Clone for Grid {
    fn clone(&self) -> Self {
        Grid { width: self.width, height: self.height, blocked: self.blocked.clone() }
    }

    /// Reuses the obstacle buffer (the derived one would not), so
    /// `Env::reset` onto a same-sized world allocates nothing.
    fn clone_from(&mut self, source: &Self) {
        self.width = source.width;
        self.height = source.height;
        self.blocked.clone_from(&source.blocked);
    }
}

/// Distance value of a cell that cannot reach the table's source.
pub const UNREACHABLE: u32 = u32::MAX;

impl Grid {
    /// A grid from its obstacle mask, row-major. Panics only on a mask whose
    /// length is not `width * height`, which callers build themselves.
    pub fn new(width: u32, height: u32, blocked: Vec<bool>) -> Grid {
        assert_eq!(blocked.len(), width as usize * height as usize, "obstacle mask size");
        Grid { width, height, blocked }
    }

    /// An obstacle-free grid.
    pub fn open(width: u32, height: u32) -> Grid {
        Grid::new(width, height, vec![false; width as usize * height as usize])
    }

    /// A grid drawn as text rows, `@` for an obstacle and anything else free.
    /// Meant for tests and examples.
    pub fn from_ascii(rows: &[&str]) -> Grid {
        let height = rows.len() as u32;
        let width = rows.first().map_or(0, |r| r.len()) as u32;
        let blocked = rows.iter().flat_map(|r| r.bytes().map(|b| b == b'@')).collect();
        Grid::new(width, height, blocked)
    }

    pub fn width(&self) -> u32 {
        self.width
    }

    pub fn height(&self) -> u32 {
        self.height
    }

    pub fn num_cells(&self) -> usize {
        self.blocked.len()
    }

    pub fn cell(&self, x: u32, y: u32) -> Cell {
        debug_assert!(x < self.width && y < self.height);
        y * self.width + x
    }

    pub fn xy(&self, c: Cell) -> (u32, u32) {
        (c % self.width, c / self.width)
    }

    pub fn contains(&self, x: i64, y: i64) -> bool {
        x >= 0 && y >= 0 && x < self.width as i64 && y < self.height as i64
    }

    pub fn is_blocked(&self, c: Cell) -> bool {
        self.blocked[c as usize]
    }

    pub fn is_free(&self, c: Cell) -> bool {
        !self.blocked[c as usize]
    }

    /// Is `(x, y)` on the map and free? Off-map counts as blocked.
    pub fn is_free_xy(&self, x: i64, y: i64) -> bool {
        self.contains(x, y) && !self.blocked[(y as usize) * self.width as usize + x as usize]
    }

    pub fn blocked_mask(&self) -> &[bool] {
        &self.blocked
    }

    pub fn obstacle_count(&self) -> usize {
        self.blocked.iter().filter(|&&b| b).count()
    }

    /// Fraction of cells that are obstacles.
    pub fn density(&self) -> f64 {
        if self.blocked.is_empty() {
            0.0
        } else {
            self.obstacle_count() as f64 / self.blocked.len() as f64
        }
    }

    /// Where `action` leads from `c`: `None` if that is off the map or an
    /// obstacle (an illegal move). `Stay` always leads to `c`.
    #[inline]
    pub fn apply(&self, c: Cell, action: Action) -> Option<Cell> {
        let w = self.width;
        let target = match action {
            Action::Stay => return Some(c),
            Action::Up => c.checked_sub(w)?,
            Action::Down => {
                let t = c + w;
                if t as usize >= self.blocked.len() {
                    return None;
                }
                t
            }
            Action::Left => {
                if c.is_multiple_of(w) {
                    return None;
                }
                c - 1
            }
            Action::Right => {
                if c % w == w - 1 {
                    return None;
                }
                c + 1
            }
        };
        if self.blocked[target as usize] { None } else { Some(target) }
    }

    /// The free 4-neighbours of `c`, in action order (up, down, left, right).
    pub fn neighbours(&self, c: Cell) -> impl Iterator<Item = Cell> + '_ {
        Action::ALL[1..].iter().filter_map(move |&a| self.apply(c, a))
    }

    /// Breadth-first distances from `source` to every cell, written into
    /// `out` (`UNREACHABLE` where there is no path, or for obstacles).
    pub fn distances_into(&self, source: Cell, out: &mut Vec<u32>, queue: &mut VecDeque<Cell>) {
        out.clear();
        out.resize(self.blocked.len(), UNREACHABLE);
        queue.clear();
        if self.is_blocked(source) {
            return;
        }
        out[source as usize] = 0;
        queue.push_back(source);
        while let Some(c) = queue.pop_front() {
            let d = out[c as usize] + 1;
            for n in self.neighbours(c) {
                if out[n as usize] == UNREACHABLE {
                    out[n as usize] = d;
                    queue.push_back(n);
                }
            }
        }
    }

    /// Breadth-first distances from `source`, as a new table.
    pub fn distances(&self, source: Cell) -> Vec<u32> {
        let mut out = Vec::new();
        self.distances_into(source, &mut out, &mut VecDeque::new());
        out
    }

    /// Labels of the 4-connected free regions: `labels[c]` is the region of
    /// free cell `c` (regions numbered from 0 in order of their first cell),
    /// `UNREACHABLE` for obstacles. Returns the labels and each region's size.
    pub fn regions(&self) -> (Vec<u32>, Vec<u32>) {
        let mut labels = vec![UNREACHABLE; self.blocked.len()];
        let mut sizes = Vec::new();
        let mut queue = VecDeque::new();
        for start in 0..self.blocked.len() as Cell {
            if self.is_blocked(start) || labels[start as usize] != UNREACHABLE {
                continue;
            }
            let label = sizes.len() as u32;
            let mut size = 0;
            labels[start as usize] = label;
            queue.push_back(start);
            while let Some(c) = queue.pop_front() {
                size += 1;
                for n in self.neighbours(c) {
                    if labels[n as usize] == UNREACHABLE {
                        labels[n as usize] = label;
                        queue.push_back(n);
                    }
                }
            }
            sizes.push(size);
        }
        (labels, sizes)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn apply_respects_edges_and_obstacles() {
        let g = Grid::from_ascii(&["..@", "...", "@.."]);
        let c = |x, y| g.cell(x, y);
        assert_eq!(g.apply(c(0, 0), Action::Up), None, "off the top");
        assert_eq!(g.apply(c(0, 0), Action::Left), None, "off the left");
        assert_eq!(g.apply(c(1, 0), Action::Right), None, "into an obstacle");
        assert_eq!(g.apply(c(2, 1), Action::Right), None, "off the right, no wrap to the next row");
        assert_eq!(g.apply(c(2, 2), Action::Down), None, "off the bottom");
        assert_eq!(g.apply(c(0, 1), Action::Down), None, "into an obstacle below");
        assert_eq!(g.apply(c(1, 1), Action::Up), Some(c(1, 0)));
        assert_eq!(g.apply(c(1, 1), Action::Down), Some(c(1, 2)));
        assert_eq!(g.apply(c(1, 1), Action::Left), Some(c(0, 1)));
        assert_eq!(g.apply(c(1, 1), Action::Right), Some(c(2, 1)));
        assert_eq!(g.apply(c(1, 1), Action::Stay), Some(c(1, 1)));
    }

    #[test]
    fn distances_go_around_walls() {
        let g = Grid::from_ascii(&["...", "@@.", "..."]);
        let d = g.distances(g.cell(0, 0));
        assert_eq!(d[g.cell(0, 2) as usize], 6);
        assert_eq!(d[g.cell(0, 1) as usize], UNREACHABLE);
    }

    #[test]
    fn regions_are_labelled_with_sizes() {
        let g = Grid::from_ascii(&[".@.", "@@.", "..."]);
        let (labels, sizes) = g.regions();
        assert_eq!(sizes, vec![1, 5]);
        assert_eq!(labels[0], 0);
        assert_eq!(labels[2], 1);
        assert_eq!(labels[g.cell(0, 2) as usize], 1);
    }

    #[test]
    fn action_between_cells() {
        assert_eq!(Action::between((3, 3), (3, 2)), Some(Action::Up));
        assert_eq!(Action::between((3, 3), (4, 3)), Some(Action::Right));
        assert_eq!(Action::between((3, 3), (3, 3)), Some(Action::Stay));
        assert_eq!(Action::between((3, 3), (4, 4)), None);
    }
}
