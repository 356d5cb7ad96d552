//! The interaction graph G = (V, E): undirected, connected, no self-loops, no duplicate
//! edges. Agents are 0-based here (the paper counts from 1). The edge order is part of
//! the noise layout (edge `e` draws the `e`-th normal), so constructors fix it.

use crate::error::{Error, Result};
use crate::rng;
use std::path::Path;

/// An undirected edge `(i, j)` between agents `i` and `j`, stored as given.
pub type Edge = (u32, u32);

/// Adjacency in compressed-sparse-row form: the neighbours of agent `i` are
/// `neighbours[offsets[i]..offsets[i+1]]`, and `edge_ids` gives, for each entry, the
/// index of the edge in [`Graph::edges`] (so both ends of an edge find its shared noise).
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct Csr {
    /// `N + 1` offsets into `neighbours` and `edge_ids`.
    pub offsets: Vec<u32>,
    /// Neighbour agent of each entry.
    pub neighbours: Vec<u32>,
    /// Edge index of each entry.
    pub edge_ids: Vec<u32>,
}

/// An undirected connected graph on `n_agents` vertices.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct Graph {
    n_agents: usize,
    edges: Vec<Edge>,
    /// A short name for reports (`star`, `circle`, `file:…`).
    name: String,
}

/// The graph families the command line can name.
#[derive(Clone, Debug, PartialEq, Eq)]
pub enum GraphSpec {
    /// Agent 0 in the centre, edges (0, k).
    Star,
    /// Edges (0,1), (1,2), …, (N−2, N−1), (0, N−1): the paper's order.
    Circle,
    /// Edges (0,1), (1,2), …, (N−2, N−1).
    Path,
    /// Every pair, in lexicographic order.
    Complete,
    /// A random recursive tree: agent k ≥ 1 joins a uniformly chosen earlier agent.
    Tree,
    /// An edge list read from a file.
    File(String),
}

impl std::str::FromStr for GraphSpec {
    type Err = Error;
    fn from_str(s: &str) -> Result<Self> {
        match s {
            "star" => Ok(GraphSpec::Star),
            "circle" | "cycle" => Ok(GraphSpec::Circle),
            "path" => Ok(GraphSpec::Path),
            "complete" => Ok(GraphSpec::Complete),
            "tree" => Ok(GraphSpec::Tree),
            _ => match s.strip_prefix("file:") {
                Some(p) if !p.is_empty() => Ok(GraphSpec::File(p.to_string())),
                _ => Err(Error::invalid(
                    "--graph",
                    format!("unknown graph '{s}'"),
                    "star, circle, path, complete, tree, file:PATH (an edge list, `i j` per line, 0-based)",
                )),
            },
        }
    }
}

impl std::fmt::Display for GraphSpec {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            GraphSpec::Star => write!(f, "star"),
            GraphSpec::Circle => write!(f, "circle"),
            GraphSpec::Path => write!(f, "path"),
            GraphSpec::Complete => write!(f, "complete"),
            GraphSpec::Tree => write!(f, "tree"),
            GraphSpec::File(p) => write!(f, "file:{p}"),
        }
    }
}

crate::serde_via_str!(GraphSpec);

impl GraphSpec {
    /// Builds the graph on `n_agents` vertices; `seed` drives the random tree.
    /// A file graph takes its size from the file and checks it against `n_agents` when given.
    pub fn build(&self, n_agents: Option<usize>, seed: u64) -> Result<Graph> {
        let need = |n: Option<usize>| {
            n.ok_or_else(|| Error::invalid("--agents", "missing", "an integer N ≥ 2"))
        };
        match self {
            GraphSpec::Star => Graph::star(need(n_agents)?),
            GraphSpec::Circle => Graph::circle(need(n_agents)?),
            GraphSpec::Path => Graph::path(need(n_agents)?),
            GraphSpec::Complete => Graph::complete(need(n_agents)?),
            GraphSpec::Tree => Graph::random_tree(need(n_agents)?, seed),
            GraphSpec::File(p) => {
                let g = Graph::from_edge_list_file(Path::new(p))?;
                if let Some(n) = n_agents {
                    if n != g.n_agents() {
                        return Err(Error::invalid(
                            "--agents",
                            format!("{n} agents given but the edge list {p} has {}", g.n_agents()),
                            "the edge list's agent count, or leave --agents out",
                        ));
                    }
                }
                Ok(g)
            }
        }
    }
}

/// What is wrong with an edge list, and at which edge.
struct GraphProblem {
    edge: Option<usize>,
    problem: String,
    allowed: String,
}

/// A component for messages: its agents, the middle elided when there are many.
fn describe_component(c: &[usize]) -> String {
    let list = |s: &[usize]| s.iter().map(|v| v.to_string()).collect::<Vec<_>>().join(", ");
    if c.len() <= 8 {
        format!("{{{}}}", list(c))
    } else {
        format!("{{{}, … ({} agents), {}}}", list(&c[..4]), c.len(), list(&c[c.len() - 2..]))
    }
}

/// Largest number of agents a graph may have (the per-path state and the CSR adjacency
/// are allocated per agent).
pub const MAX_AGENTS: usize = 1 << 24;

fn check_size(n: usize, min: usize, what: &str) -> Result<()> {
    if n < min {
        return Err(Error::invalid(
            "--agents",
            format!("{} for a {what}", crate::error::counted(n as u64, "agent")),
            format!("N ≥ {min}"),
        ));
    }
    if n > MAX_AGENTS {
        return Err(Error::invalid(
            "--agents",
            format!("{n} agents"),
            format!("at most {MAX_AGENTS}"),
        ));
    }
    Ok(())
}

impl Graph {
    /// Builds and validates a graph from an edge list: every index in `0..n_agents`,
    /// no self-loops, no duplicates (in either orientation), connected.
    pub fn new(n_agents: usize, edges: Vec<Edge>, name: impl Into<String>) -> Result<Self> {
        check_size(n_agents, 2, "graph")?;
        let g = Graph { n_agents, edges, name: name.into() };
        match g.problem() {
            None => Ok(g),
            Some(GraphProblem { problem, allowed, .. }) => {
                Err(Error::invalid("--graph", problem, allowed))
            }
        }
    }

    /// The first thing wrong with the edge list, naming the edge (by index) where there
    /// is one: an index out of range, a self-loop, a repeated edge, or — for the whole
    /// graph — its connected components when there are several.
    fn problem(&self) -> Option<GraphProblem> {
        let n_agents = self.n_agents;
        let mut seen = std::collections::HashMap::with_capacity(self.edges.len());
        for (k, &(i, j)) in self.edges.iter().enumerate() {
            let at = |problem: String, allowed: String| {
                Some(GraphProblem { edge: Some(k), problem, allowed })
            };
            if i as usize >= n_agents || j as usize >= n_agents {
                return at(
                    format!("edge {k} = ({i}, {j}) has an index out of range"),
                    format!("agent indices 0..={} (0-based)", n_agents - 1),
                );
            }
            if i == j {
                return at(
                    format!("edge {k} = ({i}, {j}) is a self-loop"),
                    "edges between two different agents".into(),
                );
            }
            if let Some(first) = seen.insert((i.min(j), i.max(j)), k) {
                return at(
                    format!("edge {k} = ({i}, {j}) repeats edge {first} (the same undirected edge twice)"),
                    "each undirected edge once".into(),
                );
            }
        }
        let components = self.components();
        if components.len() > 1 {
            let shown: Vec<String> =
                components.iter().take(4).map(|c| describe_component(c)).collect();
            let more = if components.len() > 4 {
                format!(" and {} more", components.len() - 4)
            } else {
                String::new()
            };
            return Some(GraphProblem {
                edge: None,
                problem: format!(
                    "the graph is disconnected: {} components, {}{more}",
                    components.len(),
                    shown.join(", ")
                ),
                allowed: "a connected graph".into(),
            });
        }
        None
    }

    /// The connected components, each sorted, in order of their smallest agent.
    fn components(&self) -> Vec<Vec<usize>> {
        let csr = self.csr();
        let mut comp = vec![usize::MAX; self.n_agents];
        let mut out: Vec<Vec<usize>> = Vec::new();
        for start in 0..self.n_agents {
            if comp[start] != usize::MAX {
                continue;
            }
            let id = out.len();
            let mut members = vec![start];
            comp[start] = id;
            let mut stack = vec![start];
            while let Some(v) = stack.pop() {
                for k in csr.offsets[v]..csr.offsets[v + 1] {
                    let w = csr.neighbours[k as usize] as usize;
                    if comp[w] == usize::MAX {
                        comp[w] = id;
                        members.push(w);
                        stack.push(w);
                    }
                }
            }
            members.sort_unstable();
            out.push(members);
        }
        out
    }

    /// Star: agent 0 is the centre, edges (0, k) for k = 1..N−1 (eq. STAR for N = 5).
    pub fn star(n: usize) -> Result<Self> {
        check_size(n, 2, "star")?;
        let edges = (1..n as u32).map(|k| (0, k)).collect();
        Graph::new(n, edges, "star")
    }

    /// Circle: (0,1), (1,2), …, (N−2, N−1), (0, N−1), the paper's order (eq. CIRC for N = 5).
    pub fn circle(n: usize) -> Result<Self> {
        check_size(n, 3, "circle")?;
        let mut edges: Vec<Edge> = (0..n as u32 - 1).map(|k| (k, k + 1)).collect();
        edges.push((0, n as u32 - 1));
        Graph::new(n, edges, "circle")
    }

    /// Path: (0,1), (1,2), …, (N−2, N−1).
    pub fn path(n: usize) -> Result<Self> {
        check_size(n, 2, "path")?;
        let edges = (0..n as u32 - 1).map(|k| (k, k + 1)).collect();
        Graph::new(n, edges, "path")
    }

    /// Complete graph: every pair (i, j), i < j, in lexicographic order.
    pub fn complete(n: usize) -> Result<Self> {
        check_size(n, 2, "complete graph")?;
        if n > 4096 {
            return Err(Error::invalid(
                "--agents",
                format!("{n} agents for a complete graph ({} edges)", n * (n - 1) / 2),
                "N ≤ 4096 for the complete graph",
            ));
        }
        let mut edges = Vec::with_capacity(n * (n - 1) / 2);
        for i in 0..n as u32 {
            for j in i + 1..n as u32 {
                edges.push((i, j));
            }
        }
        Graph::new(n, edges, "complete")
    }

    /// A random recursive tree: agent k ≥ 1 joins a parent drawn uniformly from 0..k by
    /// the graph stream of `seed`. Edge k−1 is (parent, k).
    pub fn random_tree(n: usize, seed: u64) -> Result<Self> {
        use rand::Rng;
        check_size(n, 2, "tree")?;
        let mut r = rng::PhiloxRng::new(seed, 0, rng::STREAM_GRAPH);
        let edges = (1..n as u32).map(|k| (r.random_range(0..k), k)).collect();
        Graph::new(n, edges, "tree")
    }

    /// Reads an edge list: one `i j` pair per line (0-based), `#` starts a comment, blank
    /// lines are skipped. The agent count is the largest index plus one.
    pub fn from_edge_list_file(path: &Path) -> Result<Self> {
        let text = crate::error::read_text("--graph", path)?;
        Self::parse_edge_list(&text, path)
    }

    /// Parses the text of an edge-list file (see [`Graph::from_edge_list_file`]).
    pub fn parse_edge_list(text: &str, path: &Path) -> Result<Self> {
        let bad = |line: usize, problem: String| Error::FileContent {
            field: "--graph".into(),
            path: path.to_path_buf(),
            line,
            problem,
        };
        let mut edges = Vec::new();
        let mut lines = Vec::new();
        for (k, raw) in text.lines().enumerate() {
            let line = raw.split('#').next().unwrap_or("").trim();
            if line.is_empty() {
                continue;
            }
            let fields: Vec<&str> = line.split_whitespace().collect();
            if fields.len() != 2 {
                return Err(bad(
                    k + 1,
                    format!("expected two agent indices `i j`, found {} field(s)", fields.len()),
                ));
            }
            // An index in digits but past the largest system is named on its line, not as
            // "not an integer" (nor only later, as too many agents on no line).
            let too_large = |s: &str| {
                bad(
                    k + 1,
                    format!("agent index {s} is too large (allowed: 0 ..= {})", MAX_AGENTS - 1),
                )
            };
            let idx = |s: &str| match s.parse::<u64>() {
                Ok(i) if i < MAX_AGENTS as u64 => Ok(i as u32),
                Ok(_) => Err(too_large(s)),
                Err(_) if !s.is_empty() && s.bytes().all(|b| b.is_ascii_digit()) => {
                    Err(too_large(s))
                }
                Err(_) => {
                    Err(bad(k + 1, format!("'{s}' is not a non-negative integer agent index")))
                }
            };
            edges.push((idx(fields[0])?, idx(fields[1])?));
            lines.push(k + 1);
        }
        if edges.is_empty() {
            return Err(bad(0, "no edges".into()));
        }
        let n = edges.iter().map(|&(i, j)| i.max(j)).max().unwrap_or(0) as usize + 1;
        check_size(n, 2, "graph").map_err(|e| match e {
            Error::Invalid { problem, allowed, .. } => {
                bad(0, format!("the largest agent index makes {problem} (allowed: {allowed})"))
            }
            other => other,
        })?;
        let g = Graph { n_agents: n, edges, name: format!("file:{}", path.display()) };
        match g.problem() {
            None => Ok(g),
            // A problem with an edge is on that edge's line; one with the whole graph on none.
            Some(p) => Err(bad(p.edge.map_or(0, |e| lines[e]), p.problem)),
        }
    }

    /// Number of agents N.
    pub fn n_agents(&self) -> usize {
        self.n_agents
    }

    /// The edges in their fixed order.
    pub fn edges(&self) -> &[Edge] {
        &self.edges
    }

    /// Number of edges |E|.
    pub fn n_edges(&self) -> usize {
        self.edges.len()
    }

    /// The graph's report name.
    pub fn name(&self) -> &str {
        &self.name
    }

    /// True when |E| = N − 1 (a connected graph with that many edges is a tree).
    pub fn is_tree(&self) -> bool {
        self.edges.len() + 1 == self.n_agents
    }

    /// The degree of each agent (its number of edges).
    pub fn degrees(&self) -> Vec<u32> {
        let mut degree = vec![0u32; self.n_agents];
        for &(i, j) in &self.edges {
            degree[i as usize] += 1;
            degree[j as usize] += 1;
        }
        degree
    }

    /// The CSR adjacency; neighbours of each agent in edge order.
    pub fn csr(&self) -> Csr {
        let n = self.n_agents;
        let degree = self.degrees();
        let mut offsets = vec![0u32; n + 1];
        for v in 0..n {
            offsets[v + 1] = offsets[v] + degree[v];
        }
        let mut fill = offsets.clone();
        let m = offsets[n] as usize;
        let mut neighbours = vec![0u32; m];
        let mut edge_ids = vec![0u32; m];
        for (e, &(i, j)) in self.edges.iter().enumerate() {
            for (a, b) in [(i, j), (j, i)] {
                let slot = fill[a as usize] as usize;
                neighbours[slot] = b;
                edge_ids[slot] = e as u32;
                fill[a as usize] += 1;
            }
        }
        Csr { offsets, neighbours, edge_ids }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn paper_edge_orders() {
        assert_eq!(Graph::star(5).unwrap().edges(), &[(0, 1), (0, 2), (0, 3), (0, 4)]);
        assert_eq!(Graph::circle(5).unwrap().edges(), &[(0, 1), (1, 2), (2, 3), (3, 4), (0, 4)]);
    }

    #[test]
    fn rejects_bad_graphs() {
        assert!(Graph::new(3, vec![(0, 1)], "x").unwrap_err().to_string().contains("disconnected"));
        assert!(Graph::new(3, vec![(0, 1), (1, 1)], "x")
            .unwrap_err()
            .to_string()
            .contains("self-loop"));
        assert!(Graph::new(3, vec![(0, 1), (1, 0), (1, 2)], "x")
            .unwrap_err()
            .to_string()
            .contains("twice"));
        assert!(Graph::new(3, vec![(0, 1), (1, 3)], "x")
            .unwrap_err()
            .to_string()
            .contains("out of range"));
        // Too few agents, said in words ("1 agent", "2 agents").
        assert_eq!(
            Graph::star(1).unwrap_err().to_string(),
            "invalid --agents: 1 agent for a star (allowed: N ≥ 2)"
        );
        assert_eq!(
            Graph::circle(2).unwrap_err().to_string(),
            "invalid --agents: 2 agents for a circle (allowed: N ≥ 3)"
        );
        assert!("ring".parse::<GraphSpec>().is_err());
    }

    #[test]
    fn random_trees_are_trees_and_reproducible() {
        for seed in 0..20 {
            let g = Graph::random_tree(30, seed).unwrap();
            assert!(g.is_tree());
            assert_eq!(g, Graph::random_tree(30, seed).unwrap());
        }
        assert_ne!(Graph::random_tree(30, 1).unwrap(), Graph::random_tree(30, 2).unwrap());
    }

    #[test]
    fn csr_lists_each_edge_at_both_ends() {
        let g = Graph::circle(6).unwrap();
        let csr = g.csr();
        assert_eq!(csr.offsets.len(), 7);
        assert_eq!(csr.neighbours.len(), 12);
        for v in 0..6 {
            for k in csr.offsets[v]..csr.offsets[v + 1] {
                let (i, j) = g.edges()[csr.edge_ids[k as usize] as usize];
                let w = csr.neighbours[k as usize];
                assert!((i as usize == v && j == w) || (j as usize == v && i == w));
            }
        }
    }

    #[test]
    fn edge_list_parsing() {
        let p = Path::new("t.edges");
        let g = Graph::parse_edge_list("# square\n0 1\n1 2 # side\n\n2 3\n3 0\n", p).unwrap();
        assert_eq!(g.n_agents(), 4);
        assert_eq!(g.n_edges(), 4);
        let e = Graph::parse_edge_list("0 1\n1 x\n", p).unwrap_err().to_string();
        assert!(e.contains("line 2"), "{e}");
        let e = Graph::parse_edge_list("0 1\n2 3\n", p).unwrap_err().to_string();
        assert!(e.contains("disconnected"), "{e}");
        let e = Graph::parse_edge_list("0 1 2\n", p).unwrap_err().to_string();
        assert!(e.contains("two agent indices"), "{e}");
        for big in ["16777216", "4294967296", "99999999999999999999999"] {
            let e = Graph::parse_edge_list(&format!("0 1\n1 {big}\n"), p).unwrap_err().to_string();
            assert!(
                e.contains("line 2") && e.contains("too large") && e.contains("0 ..= 16777215"),
                "{e}"
            );
        }
    }
}
