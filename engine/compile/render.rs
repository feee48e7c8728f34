//! The graph as Graphviz DOT or Mermaid, for `seqrun graph`.
//!
//! Groups and recoveries are drawn as clusters (subgraphs), nested as in the task file;
//! junctions (a group's entry, selection and exit, a recovery's way in) as small points;
//! conditional edges with their conditions, recovery edges in their own colour. A task without
//! groups draws as it always did.

use petgraph::graph::NodeIndex;
use petgraph::visit::EdgeRef;

use super::graph::{Cluster, Node, TaskGraph};
use super::guard::EdgeStyle;

fn dot_escape(s: &str) -> String {
    s.replace('\\', "\\\\").replace('"', "\\\"")
}

fn node_label(node: &Node) -> (String, String) {
    match node {
        Node::Start => ("start".into(), "start".into()),
        Node::End => ("end".into(), "end".into()),
        Node::Abort => ("abort".into(), "abort".into()),
        Node::Fork(r) => (format!("fork:{r}"), "fork".into()),
        Node::Join(r) => (format!("join:{r}"), "join".into()),
        Node::Junction(j) => (
            j.id.clone(),
            j.id.rsplit(':').next().unwrap_or("").to_owned(),
        ),
        Node::Stage(s) => (
            s.id.clone(),
            format!("{}\n{}\n{} · τ={}", s.id, s.prompt, s.arm, s.threshold),
        ),
    }
}

/// The clusters as a tree: for each cluster, the clusters directly inside it, and the roots.
fn cluster_tree(g: &TaskGraph) -> (Vec<Vec<usize>>, Vec<usize>, Vec<Option<usize>>) {
    let cs = &g.clusters;
    // The parent of a cluster is the smallest other cluster holding all its nodes.
    let parent: Vec<Option<usize>> = (0..cs.len())
        .map(|i| {
            (0..cs.len())
                .filter(|&j| {
                    j != i
                        && cs[j].nodes.len() > cs[i].nodes.len()
                        && cs[i].nodes.iter().all(|n| cs[j].nodes.contains(n))
                })
                .min_by_key(|&j| cs[j].nodes.len())
        })
        .collect();
    let mut kids = vec![Vec::new(); cs.len()];
    let mut roots = Vec::new();
    for (i, p) in parent.iter().enumerate() {
        match p {
            Some(p) => kids[*p].push(i),
            None => roots.push(i),
        }
    }
    // Each node in its innermost cluster.
    let mut home: Vec<Option<usize>> = vec![None; g.graph.node_count()];
    for (i, c) in cs.iter().enumerate() {
        for n in &c.nodes {
            let better = home[n.index()].is_none_or(|h| cs[h].nodes.len() > c.nodes.len());
            if better {
                home[n.index()] = Some(i);
            }
        }
    }
    (kids, roots, home)
}

/// How a format draws a node's line and opens and closes a cluster.
struct Style<'a> {
    node: &'a dyn Fn(NodeIndex) -> String,
    /// The cluster's opening lines, from the cluster, its index and its indent.
    open: &'a dyn Fn(&Cluster, usize, &str) -> String,
    close: &'a str,
}

/// The nodes, each in its innermost cluster, the clusters nested as in the task file: first
/// the nodes in no cluster, then each cluster opened, its own nodes, the clusters inside it,
/// and its close. Both formats draw so.
fn nodes_and_clusters(g: &TaskGraph, out: &mut String, style: &Style<'_>) {
    let (kids, roots, home) = cluster_tree(g);
    for n in g.graph.node_indices() {
        if home[n.index()].is_none() {
            out.push_str("  ");
            out.push_str(&(style.node)(n));
        }
    }
    for &c in &roots {
        cluster(g, style, (&kids, &home), c, 1, out);
    }
}

/// Cluster `c` at `depth`, with the clusters inside it.
fn cluster(
    g: &TaskGraph,
    style: &Style<'_>,
    tree: (&[Vec<usize>], &[Option<usize>]),
    c: usize,
    depth: usize,
    out: &mut String,
) {
    let (kids, home) = tree;
    let pad = "  ".repeat(depth);
    let cl = &g.clusters[c];
    out.push_str(&(style.open)(cl, c, &pad));
    for n in &cl.nodes {
        if home[n.index()] == Some(c) {
            out.push_str(&format!("{pad}  {}", (style.node)(*n)));
        }
    }
    for &k in &kids[c] {
        cluster(g, style, tree, k, depth + 1, out);
    }
    out.push_str(&format!("{pad}{}\n", style.close));
}

fn dot_node(g: &TaskGraph, n: NodeIndex) -> String {
    let (id, label) = node_label(&g.graph[n]);
    let shape = match g.graph[n] {
        Node::Start => ", shape=circle",
        Node::End => ", shape=doublecircle",
        Node::Abort => ", shape=octagon",
        Node::Junction(_) => ", shape=point, width=0.12, xlabel=\"\\N\"",
        // Fork and join as UML activity bars.
        Node::Fork(_) | Node::Join(_) => {
            ", shape=box, style=filled, fillcolor=black, fontcolor=white, height=0.15, width=1.5"
        }
        Node::Stage(_) => "",
    };
    let label = match g.graph[n] {
        Node::Junction(_) => String::new(),
        _ => format!("label=\"{}\"", dot_escape(&label).replace('\n', "\\n")),
    };
    let attrs = if label.is_empty() {
        shape.trim_start_matches(", ").to_owned()
    } else {
        format!("{label}{shape}")
    };
    format!("\"{}\" [{attrs}];\n", dot_escape(&id))
}

pub fn dot(g: &TaskGraph) -> String {
    let mut out = format!("digraph \"{}\" {{\n", dot_escape(&g.task));
    out.push_str("  rankdir=LR;\n  node [shape=box, style=rounded, fontname=\"Helvetica\"];\n");
    out.push_str("  edge [fontname=\"Helvetica\", fontsize=10];\n");
    nodes_and_clusters(
        g,
        &mut out,
        &Style {
            node: &|n| dot_node(g, n),
            open: &|cl, _, pad| {
                format!(
                    "{pad}subgraph \"cluster_{}\" {{\n{pad}  label=\"{}\"; style={}; color=\"{}\";\n",
                    dot_escape(&cl.path),
                    dot_escape(&cl.label),
                    if cl.recovery { "dashed" } else { "rounded" },
                    if cl.recovery { "darkorange" } else { "gray50" },
                )
            },
            close: "}",
        },
    );
    for n in g.graph.node_indices() {
        for (_, to, e) in g.edges_in_order(n) {
            let style = match e.guard.style() {
                EdgeStyle::Plain => "",
                EdgeStyle::Policy => ", style=dashed",
                EdgeStyle::Rule => ", color=\"blue\", fontcolor=\"blue\"",
                EdgeStyle::Recovery => {
                    ", style=dashed, color=\"darkorange\", fontcolor=\"darkorange\""
                }
            };
            out.push_str(&format!(
                "  \"{}\" -> \"{}\" [label=\"{}\"{style}];\n",
                dot_escape(&node_label(&g.graph[n]).0),
                dot_escape(&node_label(&g.graph[to]).0),
                dot_escape(&e.guard.label())
            ));
        }
    }
    out.push_str("}\n");
    out
}

fn mermaid_escape(s: &str) -> String {
    s.replace('"', "#quot;")
}

fn mermaid_node(g: &TaskGraph, n: NodeIndex) -> String {
    let id = format!("n{}", n.index());
    match &g.graph[n] {
        Node::Start => format!("{id}((start))"),
        Node::End => format!("{id}(((end)))"),
        Node::Abort => format!("{id}{{{{abort}}}}"),
        Node::Fork(_) => format!("{id}[/\"fork\"\\]"),
        Node::Join(_) => format!("{id}[\\\"join\"/]"),
        Node::Junction(j) => format!(
            "{id}((\"{}\"))",
            mermaid_escape(j.id.rsplit(':').next().unwrap_or(""))
        ),
        Node::Stage(s) => format!(
            "{id}[\"{}<br/>{}<br/>{} · τ={}\"]",
            mermaid_escape(&s.id),
            mermaid_escape(&s.prompt),
            mermaid_escape(&s.arm),
            s.threshold
        ),
    }
}

pub fn mermaid(g: &TaskGraph) -> String {
    let mut out = String::from("flowchart LR\n");
    nodes_and_clusters(
        g,
        &mut out,
        &Style {
            node: &|n| format!("{}\n", mermaid_node(g, n)),
            open: &|cl, c, pad| format!("{pad}subgraph c{c}[\"{}\"]\n", mermaid_escape(&cl.label)),
            close: "end",
        },
    );
    for e in g.graph.edge_references() {
        let label = e.weight().guard.label();
        let line = match e.weight().guard.style() {
            EdgeStyle::Recovery => "-.->",
            EdgeStyle::Rule => "==>",
            EdgeStyle::Plain | EdgeStyle::Policy => "-->",
        };
        let arrow = if label.is_empty() {
            line.to_owned()
        } else {
            format!("{line}|\"{}\"|", mermaid_escape(&label))
        };
        out.push_str(&format!(
            "  n{} {arrow} n{}\n",
            e.source().index(),
            e.target().index()
        ));
    }
    out
}
