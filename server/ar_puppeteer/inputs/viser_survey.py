"""The study's panel on the desktop viser page: where the participant is in the protocol, and
after the trials the six 7-point Likert questions, one at a time (leader/study.py QUESTIONS).

viser callbacks only enqueue (the button pressed); the study's own thread owns the panel and
the answers (`StudyPanel.poll`), shows the next question and, after the last, a summary with a
Submit button. The study puts the protocol line on the leader's page and the questions on a
page of their own (apps/study.py); a headset participant answers there, on a desktop.
"""

from __future__ import annotations

import queue

from ar_puppeteer.leader.study import LIKERT, QUESTIONS


class StudyPanel:
    def __init__(self, server, participant: str):
        self.server = server
        self.participant = participant
        self._events: queue.Queue = queue.Queue()
        gui = server.gui
        self._folder = gui.add_folder("Study", order=-10)
        with self._folder:
            self._line = gui.add_markdown(f"participant **{participant}**")
        self._question = None
        self._buttons = None
        self._submit = None
        self.answers: dict[str, int] = {}
        self.index = 0
        self.submitted = False

    def show(self, text: str) -> None:
        """The protocol line: task, phase, trial, time left."""
        self._line.content = f"participant **{self.participant}** · {text}"

    def ask(self) -> None:
        """Start the questionnaire at its first question."""
        self.answers, self.index, self.submitted = {}, 0, False
        self._show_question()

    def _show_question(self) -> None:
        self._clear()
        gui = self.server.gui
        with self._folder:
            if self.index < len(QUESTIONS):
                key, label, text = QUESTIONS[self.index]
                self._question = gui.add_markdown(
                    f"**Question {self.index + 1} of {len(QUESTIONS)}: {label}**  \n{text}  \n"
                    "1 = strongly disagree, 7 = strongly agree" if key != "workload" else
                    f"**Question {self.index + 1} of {len(QUESTIONS)}: {label}**  \n{text}")
                self._buttons = gui.add_button_group(label, options=[str(v) for v in LIKERT])
                self._buttons.on_click(lambda ev, k=key: self._events.put(("answer", k, ev.target.value)))
            else:
                summary = ", ".join(f"{label} {self.answers[k]}" for k, label, _ in QUESTIONS)
                self._question = gui.add_markdown(f"**Your answers:** {summary}")
                self._submit = gui.add_button("Submit answers")
                self._submit.on_click(lambda _ev: self._events.put(("submit",)))

    def _clear(self) -> None:
        for handle in (self._question, self._buttons, self._submit):
            if handle is not None:
                handle.remove()
        self._question = self._buttons = self._submit = None

    def poll(self, timeout_s: float = 0.1) -> bool:
        """Apply the queued clicks (the study's thread); True once the answers are submitted."""
        try:
            ev = self._events.get(timeout=timeout_s)
        except queue.Empty:
            return self.submitted
        if ev[0] == "answer" and self.index < len(QUESTIONS) and ev[1] == QUESTIONS[self.index][0]:
            self.answers[ev[1]] = int(ev[2])
            self.index += 1
            self._show_question()
        elif ev[0] == "submit" and len(self.answers) == len(QUESTIONS):
            self.submitted = True
            self._clear()
            with self._folder:
                self._question = self.server.gui.add_markdown("Thank you: answers stored.")
        return self.submitted

    def close(self) -> None:
        self._clear()
        self._folder.remove()
