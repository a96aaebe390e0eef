/**
 * The session picker of a page that shows one session at a time (`#/ROUTE/SESSION`): a select of
 * the newest sessions that navigates on change, and a link to the session in the console.
 */

import type { Session } from "../api";
import { type App, navigate } from "../main";
import { errorBox, field, h } from "../ui";

/**
 * Append the picker to `root` and return the chosen session's id (the route's, else the newest),
 * or null when there is none to show (the request failed, or no sessions yet: `root` then says
 * so, with `empty` as the text).
 */
export async function sessionPicker(app: App, root: HTMLElement, route: string, params: string[], selectId: string, empty: string): Promise<number | null> {
  let sessions: Session[] = [];
  try {
    sessions = (await app.api.sessions({ limit: 50 })).items;
  } catch (e) {
    root.append(errorBox(e));
    return null;
  }
  const sessionId = params[0] ? Number(params[0]) : sessions[0]?.id;
  const sel = h("select", { id: selectId }, ...sessions.map((s) => h("option", { value: s.id, selected: s.id === sessionId }, `#${s.id} ${s.name}`)));
  sel.addEventListener("change", () => navigate(`/${route}/${sel.value}`));
  root.append(h("div", { class: "row" }, field("Session", sel), sessionId ? h("a", { href: `#/session/${sessionId}` }, "Open in the console") : null));
  if (!sessionId) {
    root.append(h("p", { class: "muted" }, empty));
    return null;
  }
  return sessionId;
}
