/**
 * Browse what the station holds: sessions (filter, page through), subjects (the sessions of one
 * person, by subject id or name) with delete and confirmation, the audit log, the event log.
 */

import { ApiError, ROUTES, type AuditEntry, type Session, type StationEvent } from "../api";
import { garmentName } from "../garments";
import { type App, type Cleanup, navigate } from "../main";
import { button, clear, confirmDialog, errorBox, field, fmtTime, h, missingNotice, toast } from "../ui";

const TABS = [
  { id: "sessions", text: "Sessions" },
  { id: "subjects", text: "Subjects" },
  { id: "audit", text: "Audit log" },
  { id: "events", text: "Events" },
] as const;

export async function browsePage(app: App, root: HTMLElement, params: string[]): Promise<Cleanup> {
  const tab = (TABS.find((t) => t.id === params[0])?.id ?? "sessions") as (typeof TABS)[number]["id"];
  root.append(h("h1", { class: "page-title" }, "Sessions, subjects and the audit log"));
  const tablist = h("div", { role: "tablist", "aria-label": "What to browse", class: "tabs" });
  TABS.forEach((t, i) => {
    const b = h("button", { role: "tab", type: "button", id: `tab-${t.id}`, "aria-selected": String(t.id === tab), "aria-controls": "tabpanel", tabindex: t.id === tab ? 0 : -1, onclick: () => navigate(`/browse/${t.id}`) }, t.text);
    b.addEventListener("keydown", (e: KeyboardEvent) => {
      if (e.key !== "ArrowRight" && e.key !== "ArrowLeft") return;
      const next = TABS[(i + (e.key === "ArrowRight" ? 1 : TABS.length - 1)) % TABS.length];
      navigate(`/browse/${next.id}`);
    });
    tablist.append(b);
  });
  const panel = h("div", { role: "tabpanel", id: "tabpanel", "aria-labelledby": `tab-${tab}`, class: "panel", "data-testid": `browse-${tab}` });
  root.append(tablist, panel);
  if (tab === "sessions") await sessionsTab(app, panel);
  else if (tab === "subjects") await subjectsTab(app, panel);
  else if (tab === "audit") await auditTab(app, panel);
  else await eventsTab(app, panel);
  return () => undefined;
}

/** A table that pages through a list with "Load more". */
function pagedTable<T>(panel: HTMLElement, columns: string[], fetchPage: (cursor: number | null) => Promise<{ items: T[]; next_cursor: number | null }>, row: (item: T) => HTMLTableRowElement, testid: string) {
  const tb = h("tbody");
  const more = button("Load more", () => void load(), { testid: `${testid}-more` });
  const table = h("table", { class: "list", "data-testid": testid }, h("thead", {}, h("tr", {}, ...columns.map((c) => h("th", { scope: "col" }, c)))), tb);
  const status = h("p", { class: "muted small", role: "status" });
  panel.append(table, h("div", { class: "row" }, more), status);
  let cursor: number | null = null;
  let count = 0;
  async function load() {
    more.disabled = true;
    try {
      const p = await fetchPage(cursor);
      p.items.forEach((it) => tb.append(row(it)));
      count += p.items.length;
      cursor = p.next_cursor;
      more.hidden = cursor === null;
      status.textContent = `${count} shown${cursor === null ? "" : ", more to load"}.`;
    } catch (e) {
      panel.append(errorBox(e));
      more.hidden = true;
    } finally {
      more.disabled = false;
    }
  }
  return { load, reset: () => { clear(tb); cursor = null; count = 0; return load(); } };
}

async function sessionsTab(app: App, panel: HTMLElement) {
  const state = h("select", { id: "filter-state" }, h("option", { value: "" }, "any"), h("option", { value: "open" }, "open"), h("option", { value: "closed" }, "closed"));
  panel.append(h("div", { class: "row" }, field("State", state)));
  const t = pagedTable<Session>(panel, ["#", "Name", "Subject", "Garments", "State", "Created", ""],
    (cursor) => app.api.sessions({ state: state.value || undefined, cursor, limit: 25 }),
    (s) => h("tr", {},
      h("td", {}, String(s.id)), h("td", {}, s.name), h("td", {}, s.subject_ref ?? ""),
      h("td", {}, s.garments.map(garmentName).join(", ") || "—"), h("td", {}, s.state), h("td", {}, fmtTime(s.created_at)),
      h("td", { class: "actions" }, h("a", { href: `#/session/${s.id}` }, "Open"), " ", h("a", { href: `#/plots/${s.id}` }, "Plots"), " ", h("a", { href: `#/review/${s.id}` }, "Review"))),
    "sessions-table");
  state.addEventListener("change", () => void t.reset());
  await t.load();
}

/** Sessions grouped by person: the subject id when there is one, else the name. */
export function groupSubjects(sessions: Session[]): { key: string; label: string; sessions: Session[] }[] {
  const groups = new Map<string, { key: string; label: string; sessions: Session[] }>();
  for (const s of sessions) {
    const key = s.subject_ref ? `ref:${s.subject_ref}` : `name:${s.name}`;
    const g = groups.get(key) ?? { key, label: s.subject_ref ? `${s.subject_ref} (${s.name})` : s.name, sessions: [] };
    g.sessions.push(s);
    groups.set(key, g);
  }
  return [...groups.values()];
}

async function subjectsTab(app: App, panel: HTMLElement) {
  const canDelete = app.caps?.has("DELETE", "/sessions/{id}") ?? false;
  if (!canDelete) panel.append(missingNotice("Deleting a subject", [ROUTES.deleteSession]));
  panel.append(h("p", { class: "small muted" }, "Scans of people are personal data: deleting a subject removes every session, scan, artifact and raw rotation of that person from the station. The audit log keeps who deleted what."));
  const list = h("ul", { class: "subjects", "data-testid": "subject-list" });
  panel.append(list);
  async function load() {
    clear(list);
    let all: Session[];
    try {
      all = await app.api.all((cursor) => app.api.sessions({ cursor, limit: 200 }), 2000);
    } catch (e) {
      panel.append(errorBox(e));
      return;
    }
    const groups = groupSubjects(all);
    if (!groups.length) list.append(h("li", { class: "muted" }, "No subjects."));
    for (const g of groups) {
      const del = button("Delete subject…", () => void remove(g), { cls: "danger", disabled: !canDelete, testid: `delete-${g.key}` });
      list.append(h("li", { "data-subject": g.key },
        h("strong", {}, g.label), " ",
        h("span", { class: "muted small" }, `${g.sessions.length} session${g.sessions.length === 1 ? "" : "s"}: `, ...g.sessions.flatMap((s, i) => [i ? ", " : "", h("a", { href: `#/session/${s.id}` }, `#${s.id}`)])),
        " ", del));
    }
  }
  async function remove(g: { label: string; sessions: Session[] }) {
    const name = g.sessions[0].subject_ref ?? g.sessions[0].name;
    const ok = await confirmDialog(`Delete ${g.label}?`,
      `This removes ${g.sessions.length} session(s) of this subject with every scan, artifact and raw rotation. It cannot be undone.`,
      { confirm: "Delete for good", typeToConfirm: name, danger: true });
    if (!ok) return;
    try {
      for (const s of g.sessions) await app.api.deleteSession(s.id);
      toast(`${g.label} deleted`, "ok");
    } catch (e) {
      panel.prepend(errorBox(e, { onDismiss: () => undefined }));
    }
    await load();
  }
  await load();
}

async function auditTab(app: App, panel: HTMLElement) {
  const actor = h("input", { type: "search", id: "audit-actor", placeholder: "name (token N)" });
  const form = h("form", { class: "row", role: "search" }, field("Actor starts with", actor), button("Filter", () => undefined, { type: "submit" }));
  panel.append(form);
  const holder = h("div");
  panel.append(holder);
  const show = async () => {
    clear(holder);
    const t = pagedTable<AuditEntry>(holder, ["When", "Who", "Did", "What", "Status", "From"],
      (cursor) => app.api.audit({ actor: actor.value.trim() || undefined, cursor, limit: 50 }),
      (a) => h("tr", { class: a.status >= 400 ? "refused" : "" }, h("td", {}, fmtTime(a.at)), h("td", {}, a.actor), h("td", {}, a.action), h("td", {}, h("code", {}, a.target)), h("td", {}, String(a.status)), h("td", {}, a.client)),
      "audit-table");
    await t.load();
  };
  form.addEventListener("submit", (e) => {
    e.preventDefault();
    void show();
  });
  try {
    await show();
  } catch (e) {
    if (e instanceof ApiError && e.status === 403) holder.append(errorBox(e));
    else throw e;
  }
}

async function eventsTab(app: App, panel: HTMLElement) {
  const type = h("input", { type: "search", id: "event-type", placeholder: "job., scan.ready, …" });
  const form = h("form", { class: "row", role: "search" }, field("Type starts with", type), button("Filter", () => undefined, { type: "submit" }));
  const holder = h("div");
  panel.append(form, holder);
  const show = async () => {
    clear(holder);
    const t = pagedTable<StationEvent>(holder, ["#", "When", "Type", "Session", "Data"],
      (cursor) => app.api.eventLog({ type: type.value.trim() || undefined, cursor, limit: 50 }),
      (e) => h("tr", {}, h("td", {}, String(e.id)), h("td", {}, fmtTime(e.at)), h("td", {}, e.type), h("td", {}, e.session_id == null ? "" : String(e.session_id)), h("td", { class: "small" }, h("code", {}, summarise(e.data)))),
      "events-table");
    await t.load();
  };
  form.addEventListener("submit", (e) => {
    e.preventDefault();
    void show();
  });
  await show();
}

function summarise(d: unknown): string {
  const s = JSON.stringify(d);
  return s.length > 160 ? `${s.slice(0, 157)}…` : s;
}
