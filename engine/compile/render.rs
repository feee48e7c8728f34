//! The graph as Graphviz DOT or Mermaid, for `seqrun graph`.

use petgraph::visit::EdgeRef;

use super::{Node, TaskGraph};

fn dot_escape(s: &str) -> String {
    s.replace('\\', "\\\\").replace('"', "\\\"")
}

fn node_label(node: &Node) -> (String, String) {
    match node {
        Node::Start => ("start".into(), "start".into()),
        Node::End => ("end".into(), "end".into()),
        Node::Stage(s) => (
            s.id.clone(),
            format!("{}\n{}\n{} · τ={}", s.id, s.prompt, s.arm, s.threshold),
        ),
    }
}

pub fn dot(g: &TaskGraph) -> String {
    let mut out = format!("digraph \"{}\" {{\n", dot_escape(&g.task));
    out.push_str("  rankdir=LR;\n  node [shape=box, style=rounded, fontname=\"Helvetica\"];\n");
    out.push_str("  edge [fontname=\"Helvetica\", fontsize=10];\n");
    for n in g.graph.node_indices() {
        let (id, label) = node_label(&g.graph[n]);
        let shape = match g.graph[n] {
            Node::Start => ", shape=circle",
            Node::End => ", shape=doublecircle",
            Node::Stage(_) => "",
        };
        out.push_str(&format!(
            "  \"{}\" [label=\"{}\"{shape}];\n",
            dot_escape(&id),
            dot_escape(&label).replace('\n', "\\n")
        ));
    }
    for n in g.graph.node_indices() {
        for (_, to, e) in g.edges_in_order(n) {
            let style = if e.guard.reason() == "completion" || e.guard.label().is_empty() {
                ""
            } else {
                ", style=dashed"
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

pub fn mermaid(g: &TaskGraph) -> String {
    let mut out = String::from("flowchart LR\n");
    for n in g.graph.node_indices() {
        let id = format!("n{}", n.index());
        match &g.graph[n] {
            Node::Start => out.push_str(&format!("  {id}((start))\n")),
            Node::End => out.push_str(&format!("  {id}(((end)))\n")),
            Node::Stage(s) => out.push_str(&format!(
                "  {id}[\"{}<br/>{}<br/>{} · τ={}\"]\n",
                mermaid_escape(&s.id),
                mermaid_escape(&s.prompt),
                mermaid_escape(&s.arm),
                s.threshold
            )),
        }
    }
    for e in g.graph.edge_references() {
        let label = e.weight().guard.label();
        let arrow = if label.is_empty() {
            "-->".to_owned()
        } else {
            format!("-->|\"{}\"|", mermaid_escape(&label))
        };
        out.push_str(&format!(
            "  n{} {arrow} n{}\n",
            e.source().index(),
            e.target().index()
        ));
    }
    out
}
