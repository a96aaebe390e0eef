/**
 * Keyboard shortcuts: one registry, shown in the UI (the "?" dialog and on each button through
 * `aria-keyshortcuts` and a <kbd> hint).
 *
 * A combo reads like "Control+Z", "Shift+?", "g", "Escape" (the `aria-keyshortcuts` syntax).
 * Single-key shortcuts do not fire while typing in a field; combos with Control/Alt/Meta do.
 */

export interface Shortcut {
  keys: string;
  description: string;
  run: (e: KeyboardEvent) => void;
  /** Only while this returns true (e.g. only while a capture runs). */
  when?: () => boolean;
}

function normalise(combo: string): string {
  const parts = combo.split("+").map((p) => p.trim()).filter(Boolean);
  const key = parts.pop() ?? "";
  const mods = parts.map((m) => m.toLowerCase()).map((m) => (m === "ctrl" ? "control" : m)).sort();
  return [...mods, key.length === 1 ? key.toLowerCase() : key.toLowerCase()].join("+");
}

/** The combo a keyboard event stands for, in the normalised form. */
export function comboOf(e: Pick<KeyboardEvent, "key" | "ctrlKey" | "altKey" | "metaKey" | "shiftKey">): string {
  const mods: string[] = [];
  if (e.altKey) mods.push("alt");
  if (e.ctrlKey) mods.push("control");
  if (e.metaKey) mods.push("meta");
  // Shift is part of printable keys ("?" is Shift+/): only count it for named keys and letters.
  const key = e.key.length === 1 ? e.key.toLowerCase() : e.key.toLowerCase();
  if (e.shiftKey && (e.key.length > 1 || /[a-z]/i.test(e.key))) mods.push("shift");
  return [...mods.sort(), key].join("+");
}

export function matches(combo: string, e: Pick<KeyboardEvent, "key" | "ctrlKey" | "altKey" | "metaKey" | "shiftKey">): boolean {
  return combo.split(",").some((c) => normalise(c) === comboOf(e));
}

function typing(target: EventTarget | null): boolean {
  const el = target as HTMLElement | null;
  if (!el || !el.tagName) return false;
  const t = el.tagName.toLowerCase();
  if (t === "textarea" || t === "select" || el.isContentEditable) return true;
  if (t === "input") {
    const type = (el as HTMLInputElement).type;
    return !["checkbox", "radio", "button", "submit", "range", "color"].includes(type);
  }
  return false;
}

export class Shortcuts {
  private global: Shortcut[] = [];
  private page: Shortcut[] = [];

  constructor(target: Pick<Window, "addEventListener"> = window) {
    target.addEventListener("keydown", (e: Event) => this.handle(e as KeyboardEvent));
  }

  /** Shortcuts that stay across pages (navigation, help). */
  addGlobal(s: Shortcut): void {
    this.global.push(s);
  }

  /** Shortcuts of the page shown now (cleared when the page changes). */
  add(s: Shortcut): void {
    this.page.push(s);
  }

  clearPage(): void {
    this.page = [];
  }

  list(): { scope: string; keys: string; description: string }[] {
    return [
      ...this.page.map((s) => ({ scope: "this page", keys: s.keys, description: s.description })),
      ...this.global.map((s) => ({ scope: "everywhere", keys: s.keys, description: s.description })),
    ];
  }

  handle(e: KeyboardEvent): void {
    if (e.defaultPrevented || e.repeat) return;
    const plain = !e.ctrlKey && !e.altKey && !e.metaKey && e.key !== "Escape";
    if (plain && typing(e.target)) return;
    if (document.querySelector("dialog[open]") && e.key !== "Escape" && !e.ctrlKey) {
      // A dialog is open: only its own keys.
      const inDialog = (e.target as HTMLElement | null)?.closest?.("dialog");
      if (!inDialog) return;
    }
    for (const s of [...this.page, ...this.global]) {
      if (matches(s.keys, e) && (!s.when || s.when())) {
        e.preventDefault();
        s.run(e);
        return;
      }
    }
  }
}

/** How a combo is shown to people: "Ctrl+Z", "?", "Esc". */
export function label(combo: string): string {
  return combo
    .split(",")[0]
    .split("+")
    .map((p) => ({ Control: "Ctrl", Escape: "Esc", ArrowLeft: "←", ArrowRight: "→", ArrowUp: "↑", ArrowDown: "↓", " ": "Space" })[p] ?? (p.length === 1 ? p.toUpperCase() : p))
    .join("+");
}
